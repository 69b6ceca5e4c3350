"""Adapters: put the VLAAD risk token into a pretrained policy, exactly (no-op at init).

Every policy-stack adapter (``tfpp``, ``sb3``, ``lerobot``) exposes the same five verbs, with the
same names and meaning (Hugging Face's ``save_pretrained`` / ``from_pretrained`` convention):

=================================  ===================================================================
``inject_risk(policy, ...)``       a patched *copy* of ``policy`` that also reads the risk; every
                                   original parameter keeps its state-dict key, the new ones are
                                   zero-initialised at their last connection, so outputs are identical
                                   at init (eval mode) for every risk value
``is_risk_injected(policy)``       True for a policy returned by ``inject_risk`` (or loaded patched)
``risk_parameters(policy)``        ``dict[str, nn.Parameter]`` of the added parameters, by state-dict
                                   key; every key has a ``risk_*`` part
``save_pretrained(policy, dir)``   write a plain or patched policy (safetensors + JSON, no pickle)
``from_pretrained(dir, ...)``      load it back strictly, re-applying ``inject_risk`` for a patched
                                   checkpoint
=================================  ===================================================================

What "policy" is follows the stack: a ``TFPPStylePolicy`` (``tfpp``), an SB3 algorithm such as
``PPO`` (``sb3``; the verbs also accept its ``.policy`` module where they only read it), a LeRobot
``ACTPolicy`` / ``DiffusionPolicy`` (``lerobot``). Stack-specific extras stay beside the verbs:
SB3's ``RiskObservationWrapper`` / ``make_risk_vec_env``, LeRobot's ``inject_risk_processors``.
``vlaad_plugin.adapters.layers`` holds the exact split linear the SB3 and LeRobot adapters share;
``vlaad_plugin.adapters.pettingzoo.parallel_env`` re-exports the multi-agent simulator of
``vlaad_plugin.sim.multiagent``.

Submodules are imported on demand: each needs its stack's optional extra.
"""

__all__: list[str] = []
