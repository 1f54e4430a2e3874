"""Policy training on the epcjax environments (docs/rl.md).

* `training.ppo`: PPO with rejax on the vmapped env core (the ``rl`` extra);
* `training.apg`: gradient-based policy optimisation by BPTT through the differentiable plant;
* `training.configs`: the env keyword presets both trainers use (no trainer imports another);
* `training.residual`: the SMC baseline plus a learned correction (trained by `training.apg`);
* `training.baselines`: the SMC3 baseline (`epcjax.control.smc`) as an env policy;
* `training.evaluate`: rollouts, the Table 5.1 indices of the Section 5.6 tests;
* `training.benchmark`: SMC3 vs the learned policies on M0;
* `training.policy`: `MLPPolicy` and checkpoints;
* `training.plots`: learning curves;
* `training.common`: argument checks, CSV logs, JSON encoding;
* `training.returns`, `training.throughput`: the reports of bench/results/rl.

Nothing heavy is imported here.
"""
