import os

# One thread per test process: the machine has two cores and simulators slow six-fold when oversubscribed.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

# The longest test files, measured with `make test`'s --durations, are collected first: pytest-xdist's
# loadfile hands files out in collection order, so that the longest one (every recipe at its smoke budget)
# starts at once and the other process works through the rest meanwhile, instead of starting it last and
# running it alone at the end.
LONGEST_FIRST = ("test_reproduce.py", "test_crash_matrix.py", "test_readme.py", "test_libero.py")


def pytest_collection_modifyitems(items):
    def rank(item):
        name = item.path.name
        return LONGEST_FIRST.index(name) if name in LONGEST_FIRST else len(LONGEST_FIRST)

    items.sort(key=rank)  # stable: within a file and among the rest, the order stays pytest's
