"""The paper's experiments, built on the library (:mod:`torchrl_trgppo`) and not imported by it.

* :mod:`~torchrl_trgppo.experiments.envs` -- gymnasium environments with Baselines'
  normalisation; :mod:`~torchrl_trgppo.experiments.collector` -- collection;
* :mod:`~torchrl_trgppo.experiments.models` -- Baselines' networks, stacked per seed;
* :mod:`~torchrl_trgppo.experiments.schema` -- the training app's settings, typed;
  :mod:`~torchrl_trgppo.experiments.config` -- checked;
* :mod:`~torchrl_trgppo.experiments.trainer` -- the training loop;
* :mod:`~torchrl_trgppo.experiments.evaluate`, :mod:`~torchrl_trgppo.experiments.checkpoint`;
* :mod:`~torchrl_trgppo.experiments.report` -- tables and figures from runs;
* :mod:`~torchrl_trgppo.experiments.bandit`, :mod:`~torchrl_trgppo.experiments.bandit_map`
  -- the paper's bandits;
* :mod:`~torchrl_trgppo.experiments.cli` -- the Hydra apps (the only Hydra-aware layer).
"""
