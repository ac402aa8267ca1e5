"""Agents as pure functions, and the registry that builds them from a run config.

- :mod:`jaxsafe.algos.registry`: ``--algo`` name -> :class:`~jaxsafe.algos.common.AlgoSpec`
  (``get_algo``, ``check_cost_modes``); the only module that knows every agent.
- :mod:`jaxsafe.algos.common`: the agent protocol (``Agent``, ``AlgoSpec``), learners,
  the optimiser and the update steps every agent shares.
- :mod:`jaxsafe.algos.hyperparams`: the cost modes and the traced hyper-parameters,
  declared once.
- :mod:`jaxsafe.algos.sac`: state SAC; :mod:`jaxsafe.algos.pixel_sac`: pixel SAC, DrQ
  (:mod:`jaxsafe.algos.drq`) and SAC-AE (:mod:`jaxsafe.algos.sac_ae`), configured by
  :mod:`jaxsafe.algos.pixel_types`.
- :mod:`jaxsafe.algos.safety`, :mod:`jaxsafe.algos.augment`: array functions (cost
  critic target, safety selector, Lagrange multiplier; random crops).

Nothing is imported here, so importing one agent module does not import the others.
"""
