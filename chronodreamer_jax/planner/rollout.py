"""World-model rollouts of N candidate action sequences in one compiled call.

The history (``T_h`` tokenized ego frames, joint angles, executed actions) is shared; the N
candidates become the batch of one cached MaskGIT ``generate`` call, and the predicted video and
contact tokens are decoded to images by the tokenizer inside the same jit. The history arrays
are arguments, not constants, so one compile serves every planning step.

Dimension keys: N = candidates, T_h = history frames, T_f = future frames, S = tokens per frame,
J = joints, A = action dimension, H, W = image size.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from chronodreamer_jax import model as wm
from chronodreamer_jax import tokenizer as tok

# XLA options that put the rollout's frame and MaskGIT loops (while loops and conditionals
# included) into CUDA graphs: a planner-sized paper-config call launches ~13,000 small kernels
# (eleventh session's profile). GPU options only: the CPU compiler accepts and ignores them.
GPU_COMMAND_BUFFERS = {
    "xla_gpu_enable_command_buffer": "FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,CONDITIONAL,WHILE",
    "xla_gpu_graph_min_graph_size": 1,
}


@dataclasses.dataclass(frozen=True)
class RolloutModels:
    """The trained pieces a rollout needs (parameters are pytrees; configs are static)."""

    wm_params: dict
    wm_cfg: wm.WorldModelConfig
    tok_params: dict
    tok_cfg: tok.TokenizerConfig

    def __hash__(self):  # parameters are not hashable; identity is what matters for caching
        return id(self)


class _WeightsBound:
    """A jitted ``fn(wm_params, tok_params, *args)`` called as ``fn(*args)`` with the weights bound;
    ``lower`` compiles ahead as jit's does."""

    def __init__(self, fn, *weights):
        self.fn, self.weights = fn, weights

    def __call__(self, *args):
        return self.fn(*self.weights, *args)

    def lower(self, *args):
        return self.fn.lower(*self.weights, *args)

    def _cache_size(self):
        return self.fn._cache_size()


def make_rollout(models: RolloutModels, *, num_frames: int, maskgit_steps: int = 2, temperature: float = 0.0,
                 unmask_mode: str = "random", decode_rgb: bool = True, compiler_options: dict | None = None,
                 weights_as_arguments: bool = False):
    """A jitted ``rollout(key, history_tokens (T_h,S), history_joints (T_h,J), history_actions (T_h,A),
    candidates (N,T_f,A), history_contact_tokens (T_h,S) = None) -> (pred_rgb (N,T_f,H,W,3), pred_splat
    (N,T_f,H,W,3), pred_joints (N,T_f,J))`` with images in ``[0, 1]``, plus ``encode_history(frames
    (T_h,H,W,3) uint8) -> (T_h,S)`` (RGB frames or contact splats: one tokenizer serves both).
    ``history_contact_tokens`` is needed, and read, only when the world model has ``contact_input``.

    The history arrays may instead carry the candidates' axis, ``(N,T_h,...)``: one history per
    candidate. A history passed once is prefilled once and its keys/values read once by all N
    candidates (the fastest rollout). One broadcast to N shares its compile with N different
    dataset windows (the judge's calibration: the shapes are what jit keys on); the world model
    then finds the rows equal on device and prefills once, but reads N copies.

    ``decode_rgb=False`` leaves the predicted video tokens undecoded and returns ``pred_rgb = None``:
    the contact and oracle judges never look at the predicted RGB, and its decoding is half of the
    tokenizer's share of the call (the VLM judge needs it: see ``judge_needs_rgb``).
    ``compiler_options``: XLA options for the rollout's compile only (``jax.jit``'s), e.g.
    :data:`GPU_COMMAND_BUFFERS`, added to the world model's own (``wm.decode_compiler_options``);
    an unknown option or value raises at the first call.

    ``weights_as_arguments``: pass the two models' parameters to the compiled program as arguments
    instead of baking them in as constants (the default). The same outputs; the program then serves
    any parameters of the same shapes, and compiles faster (an H100: 32 against 40 s). Not the
    default: on an H100 the planning step was 159.8 -> 161.9 ms, and the layer scan's per-layer
    weight copies (``memcpy32_post``, ~3,300 per call) stay, since they are the scan's slices of
    the stacked weights, constants or not (docs/benchmarks.md, thirty-sixth session)."""
    cfg = models.wm_cfg
    # The world model's own decoding options first (wm.decode_compiler_options: the GEMM epilogues
    # of a tanh-GELU model on a CUDA GPU); the caller's override them.
    compiler_options = {**wm.decode_compiler_options(cfg), **(compiler_options or {})} or None
    side = int(round(cfg.S ** 0.5))
    if side * side != cfg.S:
        raise ValueError(f"world model S={cfg.S} is not a square token grid")

    def rollout_with(wm_params, tok_params, key, history_tokens_HS, history_joints_HJ, history_actions_HA,
                     candidates_NFA, history_contact_tokens_HS=None):
        # (None or not is part of the jit signature: this check runs while tracing.)
        if cfg.contact_input and history_contact_tokens_HS is None:
            raise ValueError("the world model has contact_input=True: rollout needs history_contact_tokens "
                             "(the tokenized contact splats of the history frames)")
        n = candidates_NFA.shape[0]
        t_h = history_tokens_HS.shape[-2]
        if history_tokens_HS.ndim == 3 and history_tokens_HS.shape[0] != n:
            raise ValueError(f"rollout: per-candidate history_tokens {history_tokens_HS.shape} for {n} candidates")
        # Shared (T_h, ...) or per-candidate (N, T_h, ...) histories; broadcast_to checks the shapes.
        # A history passed once (every array (T_h, ...)) is known to be shared when tracing: the
        # world model then keeps its keys/values once for all N (generate's shared_prompt=True);
        # broadcast ones are compared on device ("auto": prefilled once if equal, read N times).
        hist = [history_tokens_HS, history_joints_HJ, history_actions_HA] + (
            [history_contact_tokens_HS] if cfg.contact_input else [])
        shared = all(jnp.ndim(x) == 2 for x in hist)
        actions = jnp.concatenate([jnp.broadcast_to(history_actions_HA, (n, t_h, cfg.action_dim)),
                                   candidates_NFA], axis=1)
        out = wm.generate(wm_params, cfg, jnp.broadcast_to(history_tokens_HS, (n, t_h, cfg.S)),
                          jnp.broadcast_to(history_joints_HJ, (n, t_h, cfg.num_joints)), actions, key,
                          num_frames=num_frames, maskgit_steps=maskgit_steps, temperature=temperature,
                          unmask_mode=unmask_mode, cached=True,
                          prompt_contact=jnp.broadcast_to(history_contact_tokens_HS, (n, t_h, cfg.S))
                          if cfg.contact_input else None,  # a contact-blind model reads none
                          shared_prompt=True if shared else "auto")  # one history: prefilled once, not N times
        flat = n * num_frames
        splat = tok.decode(tok_params, models.tok_cfg, out["contact_tokens"].reshape(flat, side, side))
        shape = (n, num_frames) + splat.shape[1:]
        rgb = None
        if decode_rgb:
            rgb = tok.decode(tok_params, models.tok_cfg, out["video_tokens"].reshape(flat, side, side)).reshape(shape)
        return rgb, splat.reshape(shape), out["joints"]

    if weights_as_arguments:
        rollout = _WeightsBound(jax.jit(rollout_with, compiler_options=compiler_options), models.wm_params,
                                models.tok_params)
    else:
        rollout = jax.jit(functools.partial(rollout_with, models.wm_params, models.tok_params),
                          compiler_options=compiler_options)

    @jax.jit
    def encode_history(frames_HHW3):
        return tok.encode(models.tok_params, models.tok_cfg, frames_HHW3).reshape(frames_HHW3.shape[0], -1)

    return rollout, encode_history
