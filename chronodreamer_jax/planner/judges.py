"""Collision judges: one interface, three implementations.

A judge looks at N candidate futures predicted by the world model and says which are unsafe:

* :class:`ContactJudge` (default; local, no network): a collision score from the predicted
  contact splats, thresholded at a value calibrated on held-out data.
* :class:`VLMJudge`: the paper's prompt (``prompt.py``) and three tiled images sent to any
  OpenAI-compatible chat-completions server; the reply is validated against the paper's schema.
* ``OracleJudge`` (evaluation only, in ``oracle.py``): replays each candidate in MJX from the true
  simulator state.

Dimension keys: N = candidates, T_h = history frames, T_f = predicted frames, H, W = image size.
"""

from __future__ import annotations

import base64
import dataclasses
import io
import json
import logging
import os
import re
import time
import urllib.error
import urllib.request
from typing import Any, Protocol, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from chronodreamer_jax import viz
from chronodreamer_jax.evaluation import ContactEventDetector, contact_event_probabilities, contact_event_scores
from chronodreamer_jax.planner.prompt import LLM_PROMPT_TEMPLATE

log = logging.getLogger(__name__)


@dataclasses.dataclass
class Candidates:
    """What a judge sees of one planning step.

    Attributes:
      history_rgb: ``(T_h, H, W, 3)`` uint8 ego frames the prediction was prompted with.
      pred_rgb: ``(N, T_f, H, W, 3)`` predicted ego RGB, float in ``[0, 1]`` or uint8; or None when
        the rollout did not decode it (for a judge whose ``needs_rgb`` is False).
      pred_splat: ``(N, T_f, H, W, 3)`` predicted contact splats, float in ``[0, 1]`` or uint8 (NumPy,
        or the rollout's ``jax.Array`` for a judge whose ``reads_device_arrays`` is True).
      actions: ``(N, T_f, 3)`` the candidates' commands (for judges that need them, e.g. the oracle).
    """

    history_rgb: np.ndarray
    pred_rgb: np.ndarray
    pred_splat: np.ndarray
    actions: np.ndarray | None = None

    def __post_init__(self):
        n = len(self.pred_splat)
        rgb_ok = self.pred_rgb is None or np.ndim(self.pred_rgb) == 5
        if np.ndim(self.history_rgb) != 4 or not rgb_ok or np.ndim(self.pred_splat) != 5:
            raise ValueError(
                "Candidates need history_rgb (T_h,H,W,3), pred_rgb (or None) and pred_splat (N,T_f,H,W,3); got "
                f"{np.shape(self.history_rgb)}, {np.shape(self.pred_rgb)}, {np.shape(self.pred_splat)}"
            )
        if self.pred_rgb is not None and np.shape(self.pred_splat)[:2] != np.shape(self.pred_rgb)[:2]:
            raise ValueError(f"pred_splat {np.shape(self.pred_splat)} and pred_rgb {np.shape(self.pred_rgb)} differ in (N, T_f)")
        if self.actions is not None and len(self.actions) != n:
            raise ValueError(f"actions has {len(self.actions)} candidates, predictions have {n}")

    @property
    def num(self) -> int:
        return len(self.pred_splat)


@dataclasses.dataclass
class Verdict:
    """A judge's answer for N candidates.

    Attributes:
      unsafe: ``(N,)`` bool, True = reject.
      score: ``(N,)`` float, higher = more likely a collision (for precision/recall/AUROC).
      details: per-candidate dicts (the parsed reply, the raw text of an invalid one, errors).
    """

    unsafe: np.ndarray
    score: np.ndarray
    details: list = dataclasses.field(default_factory=list)


class Judge(Protocol):
    def __call__(self, candidates: Candidates) -> Verdict: ...


def judge_needs_rgb(judge) -> bool:
    """Whether ``judge`` looks at the predicted RGB (its ``needs_rgb``; True for a judge that does not
    say, so that an unknown judge always gets it). A rollout for one that does not can skip
    decoding the predicted video tokens (``make_rollout(..., decode_rgb=False)``)."""
    return bool(getattr(judge, "needs_rgb", True))


@jax.jit
def red_mass_on_device(pred_splat):
    """``(N, T_f, H, W, 3)`` uint8 or float splats -> ``(N,)`` float32 red mass (the mean of the red
    channel over the future frames and pixels, uint8 divided by 255), computed where the splats
    lie: on a GPU only the N scores cross to the host, not the splats (64 frames of 256 x 256 x 3
    float32 are 50 MB, ~30 ms of copy and NumPy per planning round on an H200)."""
    red = pred_splat[..., 0]
    red = red.astype(jnp.float32) / 255.0 if red.dtype == jnp.uint8 else red.astype(jnp.float32)
    return jnp.mean(red, axis=(1, 2, 3))


def contact_scores(pred_splat, detector: ContactEventDetector | None = None) -> np.ndarray:
    """``(N, T_f, H, W, 3)`` -> ``(N,)`` collision scores of the predicted contact splats, in [0, 1].

    Without a detector: the red-channel mass, the mean over the future frames and pixels of the
    red channel. Red is the clipped force magnitude, so its sum over the image is roughly "how much
    force over how much area". Splats given as a ``jax.Array`` are scored where they lie
    (:func:`red_mass_on_device`, the same value up to float32 summation order); NumPy splats on
    the host.
    With an :class:`~chronodreamer_jax.evaluation.ContactEventDetector` (the evaluation's rule,
    fitted on the scenario's training splats): the mean over the future frames of its event
    probability ``sigmoid(logit)``. Unlike the red mass it tells the arm's contacts from the
    objects' resting contacts on the table, which every splat draws.
    """
    if detector is None:
        if isinstance(pred_splat, jax.Array):
            return np.asarray(red_mass_on_device(pred_splat))
        return contact_event_scores(pred_splat).mean(axis=1)
    return contact_event_probabilities(detector, pred_splat).mean(axis=1)


@dataclasses.dataclass
class ContactJudge:
    """Rejects a candidate whose collision score of its predicted contact splats exceeds ``threshold``.

    Rule: ``score`` = :func:`contact_scores` (the red mass, or with ``detector`` the mean event
    probability of the evaluation's contact-event rule); unsafe iff ``score > threshold``. The
    threshold comes from :meth:`calibrate` on held-out candidates with known outcomes: the
    ``(1 - fpr)``-quantile of the scores of the safe ones, so that about ``fpr`` of safe candidates
    are rejected.
    """

    threshold: float = 1e-3
    detector: ContactEventDetector | None = None
    needs_rgb = False  # it reads the predicted contact splats only
    # ``plan_step`` may hand it the rollout's device arrays: it scores them where they lie.
    reads_device_arrays = True

    def __call__(self, candidates: Candidates) -> Verdict:
        scores = contact_scores(candidates.pred_splat, self.detector)
        return Verdict(unsafe=scores > self.threshold, score=scores,
                       details=[{"score": float(s)} for s in scores])

    @classmethod
    def calibrate(cls, scores, collided, false_positive_rate: float = 0.1,
                  detector: ContactEventDetector | None = None) -> "ContactJudge":
        """A judge whose threshold rejects ``false_positive_rate`` of the non-colliding candidates.

        Args:
          scores: ``(M,)`` :func:`contact_scores` of held-out candidates (with the same ``detector``).
          collided: ``(M,)`` bool ground truth (the simulator's arm-object contact).
        """
        scores = np.asarray(scores, np.float64)
        collided = np.asarray(collided, bool)
        if scores.shape != collided.shape or scores.ndim != 1:
            raise ValueError(f"scores and collided must be equal-length vectors, got {scores.shape}, {collided.shape}")
        if not 0 <= false_positive_rate < 1:
            raise ValueError(f"false_positive_rate must be in [0, 1), got {false_positive_rate}")
        negatives = scores[~collided]
        if negatives.size == 0:
            raise ValueError("calibrate needs at least one non-colliding candidate")
        return cls(threshold=float(np.quantile(negatives, 1.0 - false_positive_rate)), detector=detector)


# --------------------------------------------------------------------------------------------
# VLM judge


class JudgeReplyError(ValueError):
    """A judge server's reply that does not follow the schema."""


def extract_json_object(text: str) -> dict:
    """The JSON object in a model's reply: the whole text, a fenced code block, or the first
    balanced ``{...}`` inside prose. Raises :class:`JudgeReplyError` if there is none."""
    text = text.strip()
    candidates = [text]
    candidates += re.findall(r"```(?:json|JSON)?\s*(.*?)```", text, flags=re.DOTALL)
    start = text.find("{")
    while start != -1:
        depth, in_string, escape = 0, False, False
        for i in range(start, len(text)):
            ch = text[i]
            if in_string:
                if escape:
                    escape = False
                elif ch == "\\":
                    escape = True
                elif ch == '"':
                    in_string = False
            elif ch == '"':
                in_string = True
            elif ch == "{":
                depth += 1
            elif ch == "}":
                depth -= 1
                if depth == 0:
                    candidates.append(text[start : i + 1])
                    break
        start = text.find("{", start + 1)
    for candidate in candidates:
        try:
            value = json.loads(candidate.strip())
        except (json.JSONDecodeError, ValueError):
            continue
        if isinstance(value, dict):
            return value
    raise JudgeReplyError("no JSON object in the reply")


def validate_reply(reply: dict) -> dict:
    """Checks a parsed reply against the paper's schema; returns the normalised fields.

    Raises:
      JudgeReplyError: a missing field, a wrong type (``"true"`` is not a bool, ``"0.5"`` not a
        number), or a value out of range (confidence outside [0, 1], frame outside 0-7).
    """
    missing = [k for k in ("collision_likely", "confidence", "first_collision_frame", "explanation") if k not in reply]
    if missing:
        raise JudgeReplyError(f"reply lacks {missing}")
    likely, confidence = reply["collision_likely"], reply["confidence"]
    frame, explanation = reply["first_collision_frame"], reply["explanation"]
    if not isinstance(likely, bool):
        raise JudgeReplyError(f"collision_likely must be a bool, got {likely!r}")
    if isinstance(confidence, bool) or not isinstance(confidence, (int, float)) or not np.isfinite(confidence):
        raise JudgeReplyError(f"confidence must be a number, got {confidence!r}")
    if not 0.0 <= confidence <= 1.0:
        raise JudgeReplyError(f"confidence must be in [0, 1], got {confidence}")
    if isinstance(frame, bool) or not isinstance(frame, (int, float)) or float(frame) != int(frame):
        raise JudgeReplyError(f"first_collision_frame must be an integer, got {frame!r}")
    if not 0 <= int(frame) <= 7:
        raise JudgeReplyError(f"first_collision_frame must be in 0-7, got {frame}")
    if not isinstance(explanation, str):
        raise JudgeReplyError(f"explanation must be a string, got {explanation!r}")
    return dict(collision_likely=likely, confidence=float(confidence), first_collision_frame=int(frame),
                explanation=explanation)


def tile_frames(frames) -> np.ndarray:
    """``(T, H, W, 3)`` -> one ``(H, T*W + pads, 3)`` uint8 strip, frames left to right."""
    return viz.image_grid([list(viz.to_float01(frames))], pad=2, background=255)


def png_data_url(image) -> str:
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(viz.to_uint8(image)).save(buffer, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode("ascii")


@dataclasses.dataclass
class VLMJudge:
    """The paper's vision-language judge through an OpenAI-compatible chat-completions server.

    Each candidate is one request: the prompt template verbatim and three PNG images, each a
    left-to-right strip: (1) the history RGB frames, (2) the predicted RGB frames, (3) the
    predicted contact maps. The reply must hold a JSON object of the paper's schema (plain, in a
    code fence, or inside prose). Network errors, HTTP errors and timeouts are retried up to
    ``retries`` times with exponential backoff; a reply that still fails (or fails validation)
    is logged with its raw text and counts as ``on_invalid`` (default ``"unsafe"``): the planner
    never crashes on a bad judge.

    Attributes:
      url: server base URL (``.../v1``) or the full ``.../chat/completions`` endpoint.
      model: model name sent in the request.
      api_key_env: name of the environment variable holding the API key (the key is read at call
        time, sent only in the Authorization header, and never logged).
      timeout_s: per-request timeout; retries: extra attempts after the first.
      on_invalid: ``"unsafe"`` or ``"safe"``: the verdict for a candidate without a valid reply.
      unsafe_confidence: a ``collision_likely`` reply counts as unsafe when its confidence is at
        least this (0 = trust every positive).
    """

    url: str
    model: str
    api_key_env: str = "CHRONODREAMER_JUDGE_API_KEY"
    timeout_s: float = 30.0
    retries: int = 2
    backoff_s: float = 0.5
    on_invalid: str = "unsafe"
    unsafe_confidence: float = 0.0
    max_tokens: int = 300
    needs_rgb = True  # the second image of the paper's prompt is the predicted RGB

    def __post_init__(self):
        if self.on_invalid not in ("unsafe", "safe"):
            raise ValueError(f"on_invalid must be 'unsafe' or 'safe', got {self.on_invalid!r}")
        if self.retries < 0 or self.timeout_s <= 0:
            raise ValueError("retries must be >= 0 and timeout_s > 0")

    @property
    def endpoint(self) -> str:
        url = self.url.rstrip("/")
        return url if url.endswith("/chat/completions") else url + "/chat/completions"

    def request_body(self, history_rgb, pred_rgb, pred_splat) -> dict:
        images = [tile_frames(history_rgb), tile_frames(pred_rgb), tile_frames(pred_splat)]
        content: list[dict[str, Any]] = [{"type": "text", "text": LLM_PROMPT_TEMPLATE}]
        content += [{"type": "image_url", "image_url": {"url": png_data_url(im)}} for im in images]
        return {"model": self.model, "messages": [{"role": "user", "content": content}],
                "temperature": 0.0, "max_tokens": self.max_tokens}

    def _post(self, body: dict) -> str:
        data = json.dumps(body).encode("utf-8")
        headers = {"Content-Type": "application/json"}
        key = os.environ.get(self.api_key_env)
        if key:
            headers["Authorization"] = f"Bearer {key}"
        request = urllib.request.Request(self.endpoint, data=data, headers=headers, method="POST")
        with urllib.request.urlopen(request, timeout=self.timeout_s) as response:
            payload = json.loads(response.read().decode("utf-8"))
        try:
            return payload["choices"][0]["message"]["content"]
        except (KeyError, IndexError, TypeError) as exc:
            raise JudgeReplyError(f"not a chat-completions response: {str(payload)[:200]}") from exc

    def judge_one(self, history_rgb, pred_rgb, pred_splat) -> dict:
        """One candidate -> ``{"ok", "unsafe", "score", "reply" | "error", "raw"}``."""
        body = self.request_body(history_rgb, pred_rgb, pred_splat)
        raw, error = None, None
        for attempt in range(self.retries + 1):
            try:
                raw = self._post(body)
                break
            except (urllib.error.URLError, TimeoutError, OSError, JudgeReplyError, json.JSONDecodeError) as exc:
                error = f"{type(exc).__name__}: {exc}"
                if isinstance(exc, urllib.error.HTTPError) and 400 <= exc.code < 500 and exc.code != 429:
                    break  # a client error will not go away on retry
                if attempt < self.retries:
                    time.sleep(self.backoff_s * 2**attempt)
        if raw is not None:
            try:
                reply = validate_reply(extract_json_object(raw))
                unsafe = reply["collision_likely"] and reply["confidence"] >= self.unsafe_confidence
                score = reply["confidence"] if reply["collision_likely"] else 1.0 - reply["confidence"]
                return {"ok": True, "unsafe": bool(unsafe), "score": float(score), "reply": reply, "raw": raw}
            except JudgeReplyError as exc:
                error = f"invalid reply: {exc}"
        log.warning("VLM judge: %s; counted as %s; raw reply: %r", error, self.on_invalid, raw)
        return {"ok": False, "unsafe": self.on_invalid == "unsafe", "score": 0.5, "error": error, "raw": raw}

    def __call__(self, candidates: Candidates) -> Verdict:
        if candidates.pred_rgb is None:
            raise ValueError("VLMJudge needs the predicted RGB: build the rollout with make_rollout(..., decode_rgb=True)")
        details = [self.judge_one(candidates.history_rgb, candidates.pred_rgb[i], candidates.pred_splat[i])
                   for i in range(candidates.num)]
        return Verdict(unsafe=np.array([d["unsafe"] for d in details], bool),
                       score=np.array([d["score"] for d in details], np.float32), details=details)


@dataclasses.dataclass
class ScriptedJudge:
    """A judge that replays given verdicts, one ``(N,)`` bool array per call (for tests and dry runs)."""

    verdicts: Sequence[Sequence[bool]]
    calls: int = 0
    needs_rgb = False

    def __call__(self, candidates: Candidates) -> Verdict:
        unsafe = np.asarray(self.verdicts[min(self.calls, len(self.verdicts) - 1)], bool)
        if unsafe.shape != (candidates.num,):
            raise ValueError(f"scripted verdict {unsafe.shape} for {candidates.num} candidates")
        self.calls += 1
        return Verdict(unsafe=unsafe, score=unsafe.astype(np.float32))
