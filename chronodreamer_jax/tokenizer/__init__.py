"""FSQ image tokenizer in the shape of Cosmos DI8x8 (256x256 frames -> 32x32 tokens of 64,000 codes).

Public API: ``TokenizerConfig`` (``paper()``, ``small()``), ``init(key, cfg)``,
``encode(params, cfg, images uint8 (B,H,W,3)) -> (B,H/8,W/8) int32``,
``decode(params, cfg, tokens) -> (B,H,W,3) float32 in [0,1]``; the pieces live in ``haar``,
``fsq``, ``model``, ``losses``, ``metrics``, ``checkpoint`` (``load_tokenizer``) and
``synthetic`` (training frames until the simulation dataset exists).
"""

from chronodreamer_jax.tokenizer.model import (
    Decoder,
    Encoder,
    Tokenizer,
    TokenizerConfig,
    decode,
    encode,
    init,
    reconstruct,
)

__all__ = ["Decoder", "Encoder", "Tokenizer", "TokenizerConfig", "decode", "encode", "init", "reconstruct"]
