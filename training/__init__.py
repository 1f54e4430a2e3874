"""Policy training on the epcjax environments (issue 5; docs/rl.md).

* `training.ppo`: PPO with rejax on the vmapped env core (the ``rl`` extra);
* `training.apg`: gradient-based policy optimisation by BPTT through the differentiable plant;
* `training.baselines`: the SMC baseline of the controller issue as an env policy;
* `training.evaluate`: rollouts, the Table 5.1 indices of the Section 5.6 tests;
* `training.benchmark`: SMC3 vs the learned policies on M0;
* `training.policy`: `MLPPolicy` and checkpoints.

Nothing heavy is imported here.
"""
