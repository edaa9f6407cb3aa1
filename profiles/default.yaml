# The `default` profile (a laptop, 2 CPUs): the base every other profile overrides. Why each value:
# docs/decisions.md
profile: default
problems: [tabletop, twocar]
variants: [vanilla, constrained, constrained_both]  # the trained arms (src/trajdiff/arms.py; constrained_both:
                              # docs/decisions.md#both-terms); the baselines uniform, nearest always run
seeds: [0, 1, 2]
runtime: {threads: 2, device: auto, train_workers: auto, model_threads: 1}   # torch threads of every stage;
                              # device auto = CUDA when present; train_workers: models the train stage trains at
                              # once (auto: cores // model_threads), model_threads each (docs/decisions.md#train-workers)

problem:                      # the problem definitions (spec §2, §3)
  tabletop: {n_steps: 80, radius_range: [0.3, 1.0]}
  twocar: {n_steps: 40, radius_range: [0.5, 1.5]}

generate:                     # instances per split and random starts per instance (docs/decisions.md#data-sizes)
  tabletop: {n_train: 1000, n_val: 60, n_test: 200, starts: 6, test_starts: 4, seed: 0, dedupe_tol: 1.0e-3, max_iter: 500}
  twocar: {n_train: 700, n_val: 50, n_test: 200, starts: 5, test_starts: 4, seed: 0, dedupe_tol: 1.0e-3, max_iter: 500}

solver:
  method: ipopt               # the data generator's solver
  workers: 2
  settings:                   # warm-start menu; warmstart.<problem>.solvers picks per arm (decisions.md#solver-menu)
    ipopt: {method: ipopt, fallback: false}          # IPOPT defaults: mu_init 0.1, bound_push 0.01
    ipopt_warm:                                      # a start near an optimum: small barrier, barely pushed inside
      method: ipopt
      options: {ipopt: {mu_init: 1.0e-4, warm_start_init_point: "yes", warm_start_bound_push: 1.0e-6,
                        warm_start_mult_bound_push: 1.0e-6, bound_push: 1.0e-6, bound_frac: 1.0e-6}}
    ipopt_mu3:                                       # between the two
      method: ipopt
      options: {ipopt: {mu_init: 1.0e-3, bound_push: 1.0e-4, bound_frac: 1.0e-4}}
    sqp_osqp:                                        # SQP, exact Hessian (regularised), sparse QPs by OSQP
      method: sqpmethod
      options: {qpsol: osqp, convexify_strategy: regularize, max_iter: 50,
                qpsol_options: {error_on_fail: false, osqp: {verbose: false, eps_abs: 1.0e-8, eps_rel: 1.0e-8}}}

gt_violation: {n_points: 128, n_draws: 20, seed: 0}

model:                        # docs/decisions.md#model-and-epochs
  denoiser: mlp               # unet = the paper's 1-D U-Net; mlp = spec §5b's residual MLP
  prediction: v               # eps = the paper; v wins at laptop budgets (spec §5b)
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
  lr: 1.0e-3
  lr_schedule: cosine          # constant | cosine (decay to lr_min_ratio * lr after warmup_steps):
                               # docs/decisions.md#lr-schedule
  warmup_steps: 0
  lr_min_ratio: 0.0
  grad_clip: 1.0
  precision: fp32             # auto | fp32 | bf16 | fp16 (CUDA): the denoiser under autocast; bf16 failed on val
                              # (tabletop vanilla 54 vs 65 permille feasible: docs/decisions.md#fp32-training)
  ema_decay: 0.995
  p_uncond: 0.1
  log_every: 25
  val_every: 20
  checkpoint_every_epochs: 20
  per_problem:                # overrides for one problem; two-car: docs/decisions.md#two-car-training
    twocar: {epochs: 500, precision: auto}   # auto: bf16 where native and faster (docs/decisions.md#precision-auto)

loss:                         # per trained arm: vanilla has no options; constrained = the paper's hybrid loss
  vanilla: {}
  constrained: &paper_term    # (the anchor: constrained_both's paper term is this one)
    lam: 0.1                  # lambda of the hybrid loss
    mu_mode: per_sample       # curve = the gt_violation stage's mu_GT(k); per_sample = fresh draws [C]:
                              # docs/decisions.md#mu_gt-per-sample
    mu_draws: 8               # draws per training row for per_sample
    mu_floor: 1.0e-3          # mu_GT is floored here; the fraction of rows where it binds is logged
    vio_variance: beta        # noise of the one-step reverse sample: beta (paper) or posterior (code)
    guided: false             # true = the authors' guided x~ (two extra passes)
    guide_scale: 6.0
    guide_rescale: 0.7
  constrained_both:           # beyond the paper (in variants since 2026-12-25, issue 35 item 7): constrained's
    <<: *paper_term           # term plus the x0-estimate term beside it (docs/decisions.md#both-terms)
    x0: {lam: 3.0e-4}         # the x0 term's options (config.X0TermParams); its lambda is chosen per problem on val
    per_problem:              # a problem's overrides of these keys (x0: the whole mapping)
      twocar: {x0: {lam: 1.0e-3}}

sampling:                     # guidance = the CFG weight w, per problem (a sweep of one leaves the other cached)
  guidance: {tabletop: 4.0, twocar: 0.0}   # docs/decisions.md#cfg-weight
  violation_guidance:         # the *_guided arms: grad-V guidance of the last reverse steps, in the same pass;
    tabletop: {last_steps: 50, scale: 1.0, max_move: 0.05}   # k last steps, scale s (x sigma_t), max move per
    twocar: {last_steps: 50, scale: 0.5, max_move: 0.05}     # component: docs/decisions.md#violation-guidance
  rescale: 0.0
  sampler: ddpm
  ddim_steps: 50
  use_ema: true
  batch_size: 2000
  seed: 0
  precision: auto             # bf16 autocast where native and measured faster, else fp32 (docs/decisions.md#
                              # precision-auto); bf16 passed val: docs/decisions.md#bf16-sampling

projection:                   # the *_proj arms: terminal projection of every sample (trajdiff.online.projection)
  steps: 300                  # Adam steps on V at most, per sample: docs/decisions.md#projection-steps
  per_problem:                # overrides for one problem
    twocar: {steps: 200}       # docs/decisions.md#two-car-projection-steps
  lr: 0.03
  batch_size: 8192
  precision: fp32             # fp32 Adam steps: on val (3 seeds) the same feasible ratios within 2 permille per arm,
                              # at 0.54-0.81x the fp64 cost: docs/decisions.md#fp32-projection-and-stall-stop
  stall_window: 0             # W > 0 stops a sample whose V stays above stall_ratio x its V W steps before; 0 =
                              # off (docs/decisions.md#fp32-projection-and-stall-stop)
  stall_ratio: 0.5

sample_sizes:                 # Table 1 on test; the same statistics on val problems decide recipes
                              # (docs/decisions.md#evaluation-sizes)
  tabletop: {n_test_problems: 200, n_samples: 10, n_val_problems: 200, n_val_samples: 5}
  twocar: {n_test_problems: 200, n_samples: 10, n_val_problems: 200, n_val_samples: 5}

evaluate: {bootstrap: 2000, seed: 0, candidates_k: [1, 5, 10]}

warmstart:                    # Table 2: test problems x samples per seed, all methods' solves interleaved
  # arms: the paper's three and the projection's 2 x 2 design (docs/decisions.md#table-2-arms)
  tabletop: {n_problems: 100, n_samples: 10, order_seed: 0, arms: &table2_arms [constrained, vanilla, uniform, nearest,
      constrained_proj, vanilla_proj, uniform_proj, nearest_proj],
    solvers: {constrained_proj: ipopt_mu3, uniform_proj: ipopt_mu3, nearest_proj: ipopt_mu3}}  # decisions.md#solver-menu
  twocar: {n_problems: 100, n_samples: 10, order_seed: 0, arms: *table2_arms}   # solvers: all IPOPT defaults

time_to_solution:             # Table 3 (spec 6b): one test instance at a time, k candidates drawn for it alone, solved
  # on solver.workers processes built once; each arm's solver is warmstart.<problem>.solvers'
  # tabletop: ddim 2 steps and `trajdiff solve` without the projection, chosen on val by the time to within 1 % of
  # the best per instance (decisions.md#per-instance-recipe); twocar: ddim 5 (decisions.md#table-3-sampler)
  # and retrieval ranks 16 neighbours by t_f + V and solves the best 2 (decisions.md#per-instance-recipe)
  tabletop: {n_problems: 100, k: 4, order_seed: 0, sampler: ddim, steps: 2, project: false, arms: &table3_arms [
      constrained, constrained_proj, uniform, uniform_proj, nearest, nearest_proj], rank: {nearest: {draw: 16,
        solve: 2, penalty: 1.0}}}
  twocar: {n_problems: 100, k: 4, order_seed: 0, sampler: ddim, steps: 5, arms: *table3_arms}
  # project_precision (default fp64): the *_proj arms' per-instance projection; fp64 runs in CasADi row by row
  # (projection.project engine casadi), torch's fp64 Adam path within 1e-11 and 2-3x faster than torch's fp32 at
  # a batch of k = 4 (docs/benchmarks.md#online_pathpy)
