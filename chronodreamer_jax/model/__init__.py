"""The ChronoDreamer world model: a spatial-temporal MaskGIT transformer over factorized tokens.

Public API (pure functions; ``cfg`` is a frozen, hashable ``WorldModelConfig``):
  ``init(key, cfg) -> params``; ``apply(params, cfg, video_tokens, actions, joints, *, train)``;
  ``loss_fn(params, cfg, batch, key) -> (loss, metrics)``;
  ``generate(params, cfg, prompt_video, prompt_joints, actions, key, *, num_frames, maskgit_steps,
  temperature, unmask_mode, cached)``; ``lower_generate`` (the same call lowered, to compile it ahead);
  ``count_params(params)``; ``train_flops`` for MFU; ``decode_compiler_options(cfg)``, the XLA
  options its decoding programs compile with (none but for a tanh-GELU model on a CUDA GPU).
"""

from chronodreamer_jax.model.config import WorldModelConfig
from chronodreamer_jax.model.flops import forward_flops, train_flops
from chronodreamer_jax.model.generate import (GPU_GEMM_EPILOGUES, decode_compiler_options, generate, lower_generate,
                                              masked_counts, maskgit_decode_frame)
from chronodreamer_jax.model.maskgit import corrupt_and_mask, loss_fn, mask_probabilities
from chronodreamer_jax.model.transformer import apply, count_params, factorize, init, unfactorize

__all__ = [
    "WorldModelConfig", "init", "apply", "loss_fn", "generate", "lower_generate", "count_params", "factorize",
    "unfactorize", "corrupt_and_mask", "mask_probabilities", "maskgit_decode_frame", "masked_counts", "train_flops",
    "forward_flops", "decode_compiler_options", "GPU_GEMM_EPILOGUES",
]
