# The `paper` profile: the paper's full sizes (a GPU and many cores). Overrides default.yaml.
# Why each value: docs/decisions.md#the-paper-profile
generate:
  tabletop: {n_train: 2700, n_val: 100, n_test: 200, starts: 100, test_starts: 20}
  twocar: {n_train: 3000, n_val: 100, n_test: 500, starts: 100, test_starts: 20}
solver: {workers: 16}
runtime: {train_workers: 1, model_threads: 2}      # one model at a time on the GPU
gt_violation: {n_points: 128, n_draws: 100}
model: {denoiser: unet, prediction: eps, base_width: 128, mults: [4, 4, 8]}
train: {epochs: 200, batch_size: 512, lr: 8.0e-5, lr_schedule: constant, precision: fp32, per_problem: {twocar: {epochs: 200, precision: fp32}}}   # the authors: constant lr, fp32
sample_sizes:
  tabletop: {n_test_problems: 200, n_samples: 10, n_val_problems: 200, n_val_samples: 10}
  twocar: {n_test_problems: 500, n_samples: 10, n_val_problems: 500, n_val_samples: 10}
warmstart:                      # the paper used 20 problems; ours >= 100 (spec §6)
  tabletop: {n_problems: 100, n_samples: 10, arms: null}   # every arm (default.yaml: the 2 x 2 design's)
  twocar: {n_problems: 100, n_samples: 10, arms: null}
sampling: {guidance: {tabletop: 4.0, twocar: 4.0}, precision: fp32}   # the paper's w for both problems; fp32 as the paper
loss:
  constrained: {mu_mode: curve}   # the paper's mu_GT(k) curve (spec §5)
  constrained_both: {mu_mode: curve}   # its paper term as constrained's
