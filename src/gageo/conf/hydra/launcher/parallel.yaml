# @package hydra.launcher
# A sweep's jobs side by side on this machine, each in its own process (Hydra's joblib launcher; optional
# extra: pip install "gageo[parallel]", part of `make setup`):
#   python src/train.py -m hydra/launcher=parallel +experiment=ablation_loss seed=0,1,2
# n_jobs processes at a time; joblib gives each cpu_count // n_jobs threads (OMP_NUM_THREADS set by the
# user wins). On a 2-core CPU two one-thread jobs train more pairs per second together than one job
# with two threads (benchmarks/bench_parallel_jobs.py measures it on your machine). Memory: n_jobs
# times one job's (about 0.8 GB each at the laptop scale). CPU only: never combine with trainer.devices > 1.
defaults:
  - joblib

n_jobs: 2
