"""What vg3s knows about the machine it runs on: the host, the precision ``auto`` picks, the thread policy.

* :mod:`~vg3s.system.host`: CPU model, the ISA features that matter, usable cores, memory; the one-line host
  description every benchmark prints first.
* :mod:`~vg3s.system.precision`: ``compute_dtype: auto`` -> bf16 on CUDA and on CPUs with native bf16 matrix
  support (AVX512-BF16 / AMX / Arm BF16, confirmed by a timed probe cached per CPU), float32 elsewhere.
* :mod:`~vg3s.system.threads`: passive OpenMP waiting and a thread count that follows the cores this process
  may really use, so a step does not collapse when other processes share the cores.

``python -m vg3s doctor``, which reports these facts and times the demo, is :mod:`vg3s.engine.doctor`: it builds a
model, so it sits above the components this package is below.

:mod:`~vg3s.system.host` and :mod:`~vg3s.system.threads` do not import torch (``threads`` imports it inside
the functions that need it), so the ``vg3s`` command can set the thread policy before torch is loaded.
"""
