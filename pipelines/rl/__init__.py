"""Online meta-RL: rolling a policy out, PPO, ``craft finetune`` and ``craft evaluate``.

    rollout      play(venv, actor): one meta-episode per environment, the one way to act
    ppo          PPO's pieces (GAE with truncation, the clipped update, the return scaler)
    belief_updates   the belief's own online ELBO updates and their replay buffer
    finetune     the training command; checkpoints and experience its plumbing
    scoring      the paper's per-task figures of played meta-episodes
    evaluate     the evaluation command; official (metaworld's own) and report (report.md)
"""

# ``--belief oracle``: the hidden goal in place of a belief, an upper bound for research, never
# a result; what every report, plot and table calls it (here, so that reading a run's label
# imports nothing)
ORACLE = "oracle"
ORACLE_LABEL = "oracle (goal given)"


def oracle_label(goal_noise: float = 0.0) -> str:
    """The oracle's label, with the std of the error it sees the goal through where it has one
    (``--oracle-noise``): a ceiling for a belief of that precision, not for every belief."""
    if not goal_noise:
        return ORACLE_LABEL
    return f"oracle (goal given, error std {goal_noise:g} m)"
