"""Experimental Pallas (Triton) kernels for the action expert's ``denoise``, and their benchmarks.

Nothing here runs by default: XLA's ops were as fast or faster on the H100 / H200 at full size (see
``favla/kernels/README.md`` and ``docs/performance.md``). Each kernel is switched on by a field of
``favla.models.impl.ImplConfig`` and computes what XLA's path computes (the tests check each one against XLA in
Pallas' interpreter and lower it for CUDA on the CPU). ``favla.models`` imports these modules only inside the
branches that an ``ImplConfig`` opts into.

- :mod:`cached_attention`: the action tokens' attention over the prefix KV cache, one kernel per layer-step.
- :mod:`adapter_kernel`: the force adapter's update, one kernel per layer-step.
- :mod:`expert_kernels`: the expert's four weight products of a later Euler step, one kernel each.
- :mod:`expert_step`: every expert layer of an Euler step as one persistent kernel (:mod:`step_dispatch` is how
  ``denoise`` calls it).
- :mod:`pallas_common`: what the kernels share (interpreter fallback, Triton parameters, a grid-wide barrier).
- :mod:`bench`, :mod:`persistent`, :mod:`step_kernel`: ``python -m favla.kernels.bench`` times each kernel alone
  against XLA's ops over block sizes; ``persistent`` is a probe of the four products as one persistent kernel.
"""
