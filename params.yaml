# Rendered from profiles/ by `python -m trajdiff.infra.config use default`; sweep with dvc exp run -S key=value.
profile: default
problems: [tabletop, twocar]
variants: [vanilla, constrained, constrained_both]
seeds: [0, 1, 2]
runtime: {threads: 2, device: auto, train_workers: auto, model_threads: 1}
problem:
  tabletop:
    n_steps: 80
    radius_range: [0.3, 1.0]
  twocar:
    n_steps: 40
    radius_range: [0.5, 1.5]
generate:
  tabletop: {n_train: 1000, n_val: 60, n_test: 200, starts: 6, test_starts: 4, seed: 0, dedupe_tol: 0.001,
    max_iter: 500}
  twocar: {n_train: 700, n_val: 50, n_test: 200, starts: 5, test_starts: 4, seed: 0, dedupe_tol: 0.001,
    max_iter: 500}
solver:
  method: ipopt
  workers: 2
  settings:
    ipopt: {method: ipopt, fallback: false}
    ipopt_warm:
      method: ipopt
      options:
        ipopt: {mu_init: 0.0001, warm_start_init_point: 'yes', warm_start_bound_push: 1.0e-06, warm_start_mult_bound_push: 1.0e-06,
          bound_push: 1.0e-06, bound_frac: 1.0e-06}
    ipopt_mu3:
      method: ipopt
      options:
        ipopt: {mu_init: 0.001, bound_push: 0.0001, bound_frac: 0.0001}
    sqp_osqp:
      method: sqpmethod
      options:
        qpsol: osqp
        convexify_strategy: regularize
        max_iter: 50
        qpsol_options:
          error_on_fail: false
          osqp: {verbose: false, eps_abs: 1.0e-08, eps_rel: 1.0e-08}
gt_violation: {n_points: 128, n_draws: 20, seed: 0}
model:
  denoiser: mlp
  prediction: v
  diffusion_steps: 500
  base_width: 32
  mults: [1, 2, 4]
  mlp_width: 384
  mlp_blocks: 4
  cond_hidden: [256, 512]
  null_token: learned
train:
  epochs: 220
  batch_size: 256
  lr: 0.001
  lr_schedule: cosine
  warmup_steps: 0
  lr_min_ratio: 0.0
  grad_clip: 1.0
  precision: fp32
  ema_decay: 0.995
  p_uncond: 0.1
  log_every: 25
  val_every: 20
  checkpoint_every_epochs: 20
  per_problem:
    twocar: {epochs: 500, precision: auto}
loss:
  vanilla: {}
  constrained: {lam: 0.1, mu_mode: per_sample, mu_draws: 8, mu_floor: 0.001, vio_variance: beta, guided: false,
    guide_scale: 6.0, guide_rescale: 0.7}
  constrained_both:
    lam: 0.1
    mu_mode: per_sample
    mu_draws: 8
    mu_floor: 0.001
    vio_variance: beta
    guided: false
    guide_scale: 6.0
    guide_rescale: 0.7
    x0: {lam: 0.0003}
    per_problem:
      twocar:
        x0: {lam: 0.001}
sampling:
  guidance: {tabletop: 4.0, twocar: 0.0}
  violation_guidance:
    tabletop: {last_steps: 50, scale: 1.0, max_move: 0.05}
    twocar: {last_steps: 50, scale: 0.5, max_move: 0.05}
  rescale: 0.0
  sampler: ddpm
  ddim_steps: 50
  use_ema: true
  batch_size: 2000
  seed: 0
  precision: auto
projection:
  steps: 300
  per_problem:
    twocar: {steps: 200}
  lr: 0.03
  batch_size: 8192
  precision: fp32
  stall_window: 0
  stall_ratio: 0.5
sample_sizes:
  tabletop: {n_test_problems: 200, n_samples: 10, n_val_problems: 200, n_val_samples: 5}
  twocar: {n_test_problems: 200, n_samples: 10, n_val_problems: 200, n_val_samples: 5}
evaluate:
  bootstrap: 2000
  seed: 0
  candidates_k: [1, 5, 10]
warmstart:
  tabletop:
    n_problems: 100
    n_samples: 10
    order_seed: 0
    arms: &id001 [constrained, vanilla, uniform, nearest, constrained_proj, vanilla_proj, uniform_proj,
      nearest_proj]
    solvers: {constrained_proj: ipopt_mu3, uniform_proj: ipopt_mu3, nearest_proj: ipopt_mu3}
  twocar:
    n_problems: 100
    n_samples: 10
    order_seed: 0
    arms: *id001
time_to_solution:
  tabletop:
    n_problems: 100
    k: 4
    order_seed: 0
    sampler: ddim
    steps: 2
    project: false
    arms: &id002 [constrained, constrained_proj, uniform, uniform_proj, nearest, nearest_proj]
    rank:
      nearest: {draw: 16, solve: 2, penalty: 1.0}
  twocar:
    n_problems: 100
    k: 4
    order_seed: 0
    sampler: ddim
    steps: 5
    arms: *id002
