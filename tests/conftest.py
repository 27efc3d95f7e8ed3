import os

# One thread per test process: the machine has two cores and simulators slow six-fold when oversubscribed.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MUJOCO_GL", "egl")
