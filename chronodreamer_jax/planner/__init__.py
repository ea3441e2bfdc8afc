"""Online planner: jit-batched candidate scoring by world-model rollouts, collision judges, the
rejection loop with an upward retreat, and closed-loop evaluation in MJX."""

from chronodreamer_jax.planner.judges import (  # noqa: F401
    Candidates, ContactJudge, Judge, JudgeReplyError, ScriptedJudge, Verdict, VLMJudge, contact_scores,
    judge_needs_rgb,
)
from chronodreamer_jax.planner.loop import PlanDecision, PlannerConfig, plan_step, sample_candidates  # noqa: F401
