# Dask configuration for the workers of ReebRig's batch command (and its bench and tests):
#     DASK_CONFIG=scripts/dask dask worker tcp://SCHEDULER:8786 --nworkers auto --nthreads 1
# Measured with bench-style runs of the 12-frame synthetic walk on one worker (2-core machine,
# busy): the per-frame stage took 2-3x the in-process time per frame with Dask's defaults and
# about the same time with these two settings.
distributed:
  nanny:
    pre-spawn-environ:
      # Dask's nanny sets MALLOC_TRIM_THRESHOLD_=65536 so workers hand freed memory back at
      # once; the per-frame stage allocates and frees large temporary arrays all the time, and
      # trimming after each costs it the most. Unset: glibc's own (dynamic) threshold.
      MALLOC_TRIM_THRESHOLD_: null
      # (OMP/MKL/OPENBLAS_NUM_THREADS stay 1, Dask's default: one frame per thread.)
  worker:
    profile:
      # The statistical profiler samples every task thread's stack every 10 ms, holding the GIL.
      enabled: false
