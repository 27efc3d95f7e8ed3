import os

# One thread per test process: the machine has two cores and simulators slow six-fold when oversubscribed.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "egl")

# The test files that take about a minute or more, longest first, are collected first: pytest-xdist's
# loadfile hands files out in collection order (pytest_configure below), so the two longest (every recipe
# at its smoke budget; the smoke demo with its benchmark) start at once, one per process, and the files
# handed out last, to whichever process is free, are short: both end at about one time.
LONGEST_FIRST = (
    "test_reproduce.py", "test_demo.py", "test_benchmarks.py", "test_libero.py", "test_readme.py",
    "test_gpu_benchmark.py", "test_policy.py", "test_train.py", "test_sweep.py", "test_evaluate.py", "test_api.py",
    "test_lanes.py", "test_crash_matrix.py", "test_train_distributed.py",
)


def pytest_configure(config):
    # pytest-xdist (3.x) otherwise hands out the files with the most tests first, whatever their length: the
    # recipes' file (9 tests) started 18th of 37, and the demo's, the GPU script's and the two-process training's
    # (2 tests each, a minute or more) last.
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(items):
    def rank(item):
        name = item.path.name
        return LONGEST_FIRST.index(name) if name in LONGEST_FIRST else len(LONGEST_FIRST)

    items.sort(key=rank)  # stable: within a file and among the rest, the order stays pytest's
