"""Simulation in the loop (robosuite): render state-only demos, scripted experts, rollouts.

* :mod:`ldp_data.sim.env` — envs from names or file metadata; observations in store conventions;
* :mod:`ldp_data.sim.replay` — ``ldp-data ingest render``: replay ``states``, render cameras;
* :mod:`ldp_data.sim.experts` — waypoint experts for Lift, PickPlaceCan, NutAssemblySquare;
* :mod:`ldp_data.sim.policy` — the :class:`Policy` protocol and the built-in policies;
* :mod:`ldp_data.sim.rollout` — ``ldp-data rollout``: run a policy, keep failures/successes.

robosuite is imported lazily (only when an env is built), so importing this package is cheap.
"""

from ldp_data.sim.experts import EXPERTS, Perturbation, ScriptedExpert, expert_for
from ldp_data.sim.policy import Policy, RandomPolicy, make_policy

__all__ = ["EXPERTS", "Perturbation", "Policy", "RandomPolicy", "ScriptedExpert", "expert_for", "make_policy"]
