"""The FAVLA model (and the baselines of the paper) as pure functions of a parameter tree.

- ``config``: ``ModelConfig`` (the architecture), sizes ``<variant>_<size>``; ``impl``: ``ImplConfig`` (how it runs).
- ``model``: ``init_params``, ``prefill`` (slow VLM), ``denoise`` (fast action expert), ``compute_loss``,
  ``sample_actions``, ``prepare_inference_params``; its docstring maps the paper onto the code.
- ``transformer`` (Gemma-style multi-expert decoder), ``vision`` (SigLIP-style ViT), ``force`` (TCN force tokenizer
  and force adapter), ``heads`` (force-variance head, ForceVLA's fusion block), ``lora``, ``init``, ``packing``
  (the inference calls' argument packing), ``summary`` (parameter counts), ``testing`` (synthetic inputs).

The experimental Pallas kernels are in ``favla.kernels``, imported only when an ``ImplConfig`` asks for one.
"""
