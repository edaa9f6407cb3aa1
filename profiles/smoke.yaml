# The `smoke` profile (CI): the whole pipeline in a few minutes on 2 CPUs. Overrides default.yaml.
variants: [vanilla, constrained]  # the paper's two trained arms: a third (default's constrained_both) would add 12
                                  # stages to every CI run; tests/test_training.py trains and samples it
generate:
  tabletop: {n_train: 16, n_val: 4, n_test: 6, starts: 3, test_starts: 2}
  twocar: {n_train: 12, n_val: 4, n_test: 6, starts: 3, test_starts: 2}
gt_violation: {n_points: 16, n_draws: 4}
model: {mlp_width: 64, mlp_blocks: 2, base_width: 8, cond_hidden: [32, 64]}
train: {epochs: 2, batch_size: 32, log_every: 5, val_every: 1, checkpoint_every_epochs: 1, per_problem: {twocar: {epochs: 2}}}
sample_sizes:
  tabletop: {n_test_problems: 6, n_samples: 4, n_val_problems: 6, n_val_samples: 2}
  twocar: {n_test_problems: 6, n_samples: 4, n_val_problems: 6, n_val_samples: 2}
evaluate: {bootstrap: 200}
warmstart:
  tabletop: {n_problems: 3, n_samples: 2}
  twocar: {n_problems: 3, n_samples: 2}
time_to_solution:
  tabletop: {n_problems: 2, k: 2, rank: {nearest: {draw: 4, solve: 2, penalty: 1.0}}}
  twocar: {n_problems: 2, k: 2}
