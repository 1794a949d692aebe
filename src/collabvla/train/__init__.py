"""Two-stage training (paper Sec. 3.4): ``stages`` (what each stage trains), ``trainer`` (the accelerate loop),
``checkpoint`` (training checkpoints and exact resume), ``run_config`` (a run's whole config, saved with it),
``data_order``, ``run_log`` and ``cli`` (``collabvla train``). See docs/training.md."""
