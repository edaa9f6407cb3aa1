# problems -> data -> gt curves -> models -> samples -> tables -> report
stages:
  generate:
    foreach: ${problems}
    do:
      cmd: python stages/generate.py --problem ${item}
      deps:
        - stages/generate.py
        - src/trajdiff/problems
        - src/trajdiff/dataset/generate.py
        - src/trajdiff/solving/parallel.py
      params:
        - problem.${item}
        - generate.${item}
        - solver.method         # the warm-start menu (solver.settings) is the warmstart stage's
        - solver.workers
      outs:
        - data/${item}
        - metrics/generate/${item}_timings.parquet:
            cache: false
        - metrics/generate/${item}.json:
            cache: false

  gt_violation:
    foreach: ${problems}
    do:
      cmd: python stages/gt_violation.py --problem ${item}
      deps:
        - stages/gt_violation.py
        - src/trajdiff/dataset/gt_violation.py
        - src/trajdiff/modeling/models.py              # load_normaliser
        - src/trajdiff/diffusion/schedule.py
        - src/trajdiff/problems
        - data/${item}
      params:
        - gt_violation
        - problem.${item}
        - model.diffusion_steps
        - runtime
      outs:
        - gt/${item}/curve.parquet
        - gt/${item}/curve.png
        - gt/${item}/corruption.png
        - metrics/gt_violation/${item}.json:
            cache: false
      plots:
        - gt/${item}/curve.csv:
            x: t
            y: mean
            cache: false

  train:                      # every (trained arm, seed) model of a problem; the arm's loss is params loss.<arm>
    foreach: ${problems}
    do:
      cmd: python stages/train.py --problem ${item}
      deps:
        - stages/train.py
        - src/trajdiff/modeling/training.py
        - src/trajdiff/diffusion
        - src/trajdiff/modeling/models.py
        - src/trajdiff/problems
        - data/${item}
        - gt/${item}/curve.parquet
      params:
        - model
        - train
        - loss
        - variants
        - seeds
        - runtime
        - problem.${item}
      outs:
        - models/${item}            # <variant>-<seed>.pt
        - plots/train/${item}       # <variant>-<seed>.png: the loss curves; _diag.png: the term by step bucket
        - metrics/train/${item}:    # <variant>-<seed>.json (steps, wall time, final losses), .csv (loss curve),
                                    # _val.csv (the validation losses, raw and EMA weights, per val_every epochs),
                                    # _diag.csv (the constraint term's diagnostics by diffusion-step bucket)
            cache: false

  register:                   # the problem's models into the MLflow Model Registry (the .pt files stay the source of truth)
    foreach: ${problems}
    do:
      cmd: python stages/register.py --problem ${item}
      deps:
        - stages/register.py
        - src/trajdiff/infra/tracking.py
        - src/trajdiff/modeling/models.py
        - src/trajdiff/modeling/sampler.py
        - models/${item}
      params:
        - generate.${item}.seed
        - profile
        - variants
        - seeds
      outs:
        - metrics/register/${item}.json:   # per model: name, version, alias, run
            cache: false

  sample:                     # one split each (val decides recipes, test is reported: spec §6): the raw arm, its
    matrix:                   # guided arm (same pass) and the projection of each (the <arm>_proj arms); a val-only
      problem: ${problems}    # sweep (dvc exp run ... evaluate@P-val) never runs the -test stages
      variant: ${variants}
      seed: ${seeds}
      split: [val, test]
    cmd: python stages/sample.py --problem ${item.problem} --method ${item.variant} --seed ${item.seed} --split ${item.split}
    deps:
      - stages/sample.py
      - src/trajdiff/modeling/sampler.py
      - src/trajdiff/online/projection.py
      - src/trajdiff/dataset/splits.py
      - src/trajdiff/diffusion/sampling.py
      - src/trajdiff/diffusion/guidance.py    # the *_guided arms
      - src/trajdiff/arms.py
      - src/trajdiff/diffusion/losses.py      # cfg_combine, the noise draws
      - src/trajdiff/diffusion/schedule.py
      - src/trajdiff/diffusion/precision.py
      - src/trajdiff/diffusion/denoiser.py
      - src/trajdiff/modeling/models.py
      - src/trajdiff/problems
      - data/${item.problem}/problems.parquet
      - data/${item.problem}/normalisation.json   # the projection runs' MLflow inputs
      - models/${item.problem}/${item.variant}-${item.seed}.pt
    params:
      - sampling.guidance.${item.problem}
      - sampling.violation_guidance.${item.problem}
      - sampling.rescale
      - sampling.sampler
      - sampling.ddim_steps
      - sampling.use_ema
      - sampling.batch_size
      - sampling.seed
      - sampling.precision
      - projection
      - sample_sizes.${item.problem}
      - generate.${item.problem}.seed
      - problem.${item.problem}
      - runtime
    outs:
      - samples/${item.split}/${item.problem}/${item.variant}-${item.seed}.parquet
      - metrics/sample/${item.split}/${item.problem}/${item.variant}-${item.seed}.json:
          cache: false
      - samples/${item.split}/${item.problem}/${item.variant}_guided-${item.seed}.parquet
      - metrics/sample/${item.split}/${item.problem}/${item.variant}_guided-${item.seed}.json:
          cache: false
      - samples/${item.split}/${item.problem}/${item.variant}_proj-${item.seed}.parquet
      - metrics/sample/${item.split}/${item.problem}/${item.variant}_proj-${item.seed}.json:
          cache: false
      - samples/${item.split}/${item.problem}/${item.variant}_guided_proj-${item.seed}.parquet
      - metrics/sample/${item.split}/${item.problem}/${item.variant}_guided_proj-${item.seed}.json:
          cache: false

  sample_uniform:             # the uniform baseline and its projection (uniform_proj), one split each
    matrix:
      problem: ${problems}
      split: [val, test]
    cmd: python stages/sample.py --problem ${item.problem} --method uniform --split ${item.split}
    deps:
      - stages/sample.py
      - src/trajdiff/modeling/sampler.py
      - src/trajdiff/online/projection.py
      - src/trajdiff/dataset/splits.py
      - src/trajdiff/arms.py
      - src/trajdiff/modeling/models.py            # load_normaliser
      - src/trajdiff/problems
      - data/${item.problem}/problems.parquet
      - data/${item.problem}/normalisation.json
    params:
      - sampling.seed
      - seeds
      - projection
      - sample_sizes.${item.problem}
      - generate.${item.problem}.seed
      - problem.${item.problem}
      - runtime
    outs:
      - samples/${item.split}/${item.problem}/uniform.parquet
      - metrics/sample/${item.split}/${item.problem}/uniform.json:
          cache: false
      - samples/${item.split}/${item.problem}/uniform_proj.parquet
      - metrics/sample/${item.split}/${item.problem}/uniform_proj.json:
          cache: false

  sample_nearest:             # the retrieval baseline (the train split's solutions) and its projection (nearest_proj)
    matrix:
      problem: ${problems}
      split: [val, test]
    cmd: python stages/sample.py --problem ${item.problem} --method nearest --split ${item.split}
    deps:
      - stages/sample.py
      - src/trajdiff/modeling/sampler.py
      - src/trajdiff/online/projection.py
      - src/trajdiff/dataset/splits.py
      - src/trajdiff/arms.py
      - src/trajdiff/modeling/models.py            # load_normaliser
      - src/trajdiff/dataset/generate.py          # load_split: the train split's solutions
      - src/trajdiff/problems
      - data/${item.problem}/problems.parquet
      - data/${item.problem}/solutions.parquet
      - data/${item.problem}/normalisation.json
    params:
      - seeds
      - projection
      - sample_sizes.${item.problem}
      - generate.${item.problem}.seed
      - problem.${item.problem}
      - runtime
    outs:
      - samples/${item.split}/${item.problem}/nearest.parquet
      - metrics/sample/${item.split}/${item.problem}/nearest.json:
          cache: false
      - samples/${item.split}/${item.problem}/nearest_proj.parquet
      - metrics/sample/${item.split}/${item.problem}/nearest_proj.json:
          cache: false

  warmstart:                  # Table 2: test problems, all methods' solves interleaved
    foreach: ${problems}
    do:
      cmd: python stages/warmstart.py --problem ${item}
      deps:
        - stages/warmstart.py
        - src/trajdiff/arms.py
        - src/trajdiff/evaluation/warmstart.py
        - src/trajdiff/solving/parallel.py
        - src/trajdiff/problems
        - data/${item}/problems.parquet
        - data/${item}/attempts.parquet
        - samples/test/${item}
        - metrics/sample/test/${item}       # the sampling time per sample of each model
      params:
        - warmstart.${item}
        - solver
        - seeds
        - variants
        - problem.${item}
      outs:
        - tables/test/${item}/warmstart.parquet
        - metrics/warmstart/${item}.json:    # per method: convergence and median total time (MLflow has it too)
            cache: false

  time_to_solution:           # Table 3: test instances one at a time, each arm's k candidates solved in a pool
    foreach: ${problems}
    do:
      cmd: python stages/time_to_solution.py --problem ${item}
      deps:
        - stages/time_to_solution.py
        - src/trajdiff/evaluation/time_to_solution.py
        - src/trajdiff/evaluation/bootstrap.py      # json_float
        - src/trajdiff/online/instance.py
        - src/trajdiff/online/result.py
        - src/trajdiff/solving/pool.py
        - src/trajdiff/solving/parallel.py
        - src/trajdiff/evaluation/warmstart.py            # arm_solvers, best_known
        - src/trajdiff/modeling/sampler.py
        - src/trajdiff/online/projection.py
        - src/trajdiff/arms.py
        - src/trajdiff/dataset/splits.py
        - src/trajdiff/diffusion
        - src/trajdiff/modeling/models.py
        - src/trajdiff/problems
        - data/${item}/problems.parquet
        - data/${item}/attempts.parquet       # the data generator's best known objective of each instance
        - data/${item}/solutions.parquet      # the retrieval arms' index (the train split)
        - data/${item}/normalisation.json
        - models/${item}
      params:
        - time_to_solution.${item}
        - warmstart.${item}            # its solvers (arm -> solver.settings entry); not always written out
        - solver
        - sampling.guidance.${item}
        - sampling.violation_guidance.${item}
        - sampling.sampler
        - sampling.ddim_steps
        - sampling.use_ema
        - sampling.seed
        - sampling.precision
        - projection
        - evaluate.bootstrap
        - evaluate.seed
        - seeds
        - variants
        - generate.${item}.seed
        - generate.${item}.max_iter
        - problem.${item}
        - runtime
      outs:
        - tables/test/${item}/time_to_solution.parquet   # one row per solve: its end time from the instance's arrival
        - tables/test/${item}/time_to_solution.json:     # Table 3 of this problem (the report's input)
            cache: false
        - plots/time_to_solution/${item}.png:            # the anytime curves, in git (the report links them)
            cache: false
        - metrics/headline/time_to_solution_${item}.json:  # the issue's headline keys; an out, not a DVC metric:
            cache: false                                    # its 30-odd numbers would crowd `dvc exp show`

  evaluate:                   # Table 1 of one split, two-level paired bootstraps
    matrix:
      problem: ${problems}
      split: [val, test]
    cmd: python stages/evaluate.py --problem ${item.problem} --split ${item.split}
    deps:
      - stages/evaluate.py
      - src/trajdiff/arms.py
      - src/trajdiff/evaluation/paper_tables.py
      - src/trajdiff/evaluation/bootstrap.py
      - src/trajdiff/evaluation/figures.py
      - src/trajdiff/dataset/splits.py
      - samples/${item.split}/${item.problem}
      - data/${item.problem}/attempts.parquet      # best known objective of each solved problem
      - src/trajdiff/evaluation/warmstart.py                  # best_known
    params:
      - evaluate
      - seeds
      - variants
    outs:
      - tables/${item.split}/${item.problem}/table1.csv
      - tables/${item.split}/${item.problem}/violation_cdf.png
      - tables/${item.split}/${item.problem}/violation_hist.png
      - tables/${item.split}/${item.problem}/table1.json:    # the whole Table 1 of this split
          cache: false
      - tables/${item.split}/${item.problem}/violation_log10_quantiles.csv:
          cache: false
    metrics:                  # the few numbers `dvc exp show` compares
      - metrics/headline/${item.split}/${item.problem}.json:
          cache: false

  report:
    cmd: python stages/report.py
    deps:
      - stages/report.py
      - src/trajdiff/arms.py
      - src/trajdiff/report/document.py
      - src/trajdiff/report/claims.py
      - src/trajdiff/report/table3.py   # Table 3, from tables/test/<problem>/time_to_solution.json
      - src/trajdiff/evaluation/time_to_solution.py
      - src/trajdiff/report/headline.py    # the headline block of reports/report.md
      - src/trajdiff/report/beyond_paper.py
      - src/trajdiff/report/term_diagnostics.py   # where the constraint term acts, from metrics/train/<problem>/*_diag.csv
      - src/trajdiff/report/timing.py      # where the time went (the stages' start-up and work, from MLflow)
      - src/trajdiff/diffusion/diagnostics.py
      - src/trajdiff/evaluation/figures.py
      - src/trajdiff/evaluation/paper_tables.py
      - src/trajdiff/evaluation/bootstrap.py
      - tables
      - gt
      - samples/test
      - metrics/sample/test        # the projection's cost and moves per sample
      - metrics/train              # the constraint terms' training diagnostics
      - data
    params:
      - problems
      - variants
      - seeds
      - profile
      - evaluate
      - solver.method
      - projection
      - sampling.violation_guidance
    outs:                     # in git, so a reader sees the report on the forge without running anything
      - reports/report.md:
          cache: false
      - reports/figures:
          cache: false
      - reports/summary.json:
          cache: false
    metrics:                  # Table 2's headline beside Table 1's (metrics/headline/<split>/<problem>.json)
      - metrics/headline/table2.json:
          cache: false

plots:
  - gt_curves:
      template: linear
      x: t
      y:
        gt/tabletop/curve.csv: mean
        gt/twocar/curve.csv: mean
  - violation_quantiles:      # the violation ECDFs, turned: `dvc plots diff` overlays experiments
      template: linear
      x: level
      y:
        tables/val/tabletop/violation_log10_quantiles.csv: [constrained, vanilla, uniform, constrained_proj, uniform_proj, constrained_guided]
        tables/val/twocar/violation_log10_quantiles.csv: [constrained, vanilla, uniform, constrained_proj, uniform_proj, constrained_guided]
        tables/test/tabletop/violation_log10_quantiles.csv: [constrained, vanilla, uniform, constrained_proj, uniform_proj, constrained_guided]
        tables/test/twocar/violation_log10_quantiles.csv: [constrained, vanilla, uniform, constrained_proj, uniform_proj, constrained_guided]
  - reports/figures
  # the constraint term by diffusion-step bucket (trajdiff.diffusion.diagnostics; metrics/train/P/<arm>-<seed>
  # _diag.csv of the constrained models): V(x~)/mu_GT, mu_GT, and |grad term| / |grad L_diff| per bucket
  - train_diag_ratio_tabletop:
      template: linear
      x: step
      y:
        metrics/train/tabletop/constrained-0_diag.csv: [ratio_k0_10, ratio_k10_50, ratio_k50_200, ratio_k200_up]
        metrics/train/tabletop/constrained-1_diag.csv: [ratio_k0_10, ratio_k10_50, ratio_k50_200, ratio_k200_up]
        metrics/train/tabletop/constrained-2_diag.csv: [ratio_k0_10, ratio_k10_50, ratio_k50_200, ratio_k200_up]
  - train_diag_mu_tabletop:
      template: linear
      x: step
      y:
        metrics/train/tabletop/constrained-0_diag.csv: [mu_k0_10, mu_k10_50, mu_k50_200, mu_k200_up]
        metrics/train/tabletop/constrained-1_diag.csv: [mu_k0_10, mu_k10_50, mu_k50_200, mu_k200_up]
        metrics/train/tabletop/constrained-2_diag.csv: [mu_k0_10, mu_k10_50, mu_k50_200, mu_k200_up]
  - train_diag_grad_tabletop:
      template: linear
      x: step
      y:
        metrics/train/tabletop/constrained-0_diag.csv: [g_ratio, g_ratio_k0_10, g_ratio_k10_50, g_ratio_k50_200, g_ratio_k200_up]
        metrics/train/tabletop/constrained-1_diag.csv: [g_ratio, g_ratio_k0_10, g_ratio_k10_50, g_ratio_k50_200, g_ratio_k200_up]
        metrics/train/tabletop/constrained-2_diag.csv: [g_ratio, g_ratio_k0_10, g_ratio_k10_50, g_ratio_k50_200, g_ratio_k200_up]
  - train_diag_ratio_twocar:
      template: linear
      x: step
      y:
        metrics/train/twocar/constrained-0_diag.csv: [ratio_k0_10, ratio_k10_50, ratio_k50_200, ratio_k200_up]
        metrics/train/twocar/constrained-1_diag.csv: [ratio_k0_10, ratio_k10_50, ratio_k50_200, ratio_k200_up]
        metrics/train/twocar/constrained-2_diag.csv: [ratio_k0_10, ratio_k10_50, ratio_k50_200, ratio_k200_up]
  - train_diag_mu_twocar:
      template: linear
      x: step
      y:
        metrics/train/twocar/constrained-0_diag.csv: [mu_k0_10, mu_k10_50, mu_k50_200, mu_k200_up]
        metrics/train/twocar/constrained-1_diag.csv: [mu_k0_10, mu_k10_50, mu_k50_200, mu_k200_up]
        metrics/train/twocar/constrained-2_diag.csv: [mu_k0_10, mu_k10_50, mu_k50_200, mu_k200_up]
  - train_diag_grad_twocar:
      template: linear
      x: step
      y:
        metrics/train/twocar/constrained-0_diag.csv: [g_ratio, g_ratio_k0_10, g_ratio_k10_50, g_ratio_k50_200, g_ratio_k200_up]
        metrics/train/twocar/constrained-1_diag.csv: [g_ratio, g_ratio_k0_10, g_ratio_k10_50, g_ratio_k50_200, g_ratio_k200_up]
        metrics/train/twocar/constrained-2_diag.csv: [g_ratio, g_ratio_k0_10, g_ratio_k10_50, g_ratio_k50_200, g_ratio_k200_up]
  # the training curves (plots/train/*.csv of the train stage), one plot per loss column and problem; the
  # violation terms are zero for vanilla models, so only the constrained ones are drawn; `dvc plots diff` overlays
  # experiments
  - train_loss_tabletop:
      template: linear
      x: step
      y:
        metrics/train/tabletop/vanilla-0.csv: loss
        metrics/train/tabletop/vanilla-1.csv: loss
        metrics/train/tabletop/vanilla-2.csv: loss
        metrics/train/tabletop/constrained-0.csv: loss
        metrics/train/tabletop/constrained-1.csv: loss
        metrics/train/tabletop/constrained-2.csv: loss
  - train_l_diff_tabletop:
      template: linear
      x: step
      y:
        metrics/train/tabletop/vanilla-0.csv: l_diff
        metrics/train/tabletop/vanilla-1.csv: l_diff
        metrics/train/tabletop/vanilla-2.csv: l_diff
        metrics/train/tabletop/constrained-0.csv: l_diff
        metrics/train/tabletop/constrained-1.csv: l_diff
        metrics/train/tabletop/constrained-2.csv: l_diff
  - train_l_vio_tabletop:
      template: linear
      x: step
      y:
        metrics/train/tabletop/constrained-0.csv: l_vio
        metrics/train/tabletop/constrained-1.csv: l_vio
        metrics/train/tabletop/constrained-2.csv: l_vio
  - train_ratio_mean_tabletop:
      template: linear
      x: step
      y:
        metrics/train/tabletop/constrained-0.csv: ratio_mean
        metrics/train/tabletop/constrained-1.csv: ratio_mean
        metrics/train/tabletop/constrained-2.csv: ratio_mean
  - train_floor_frac_tabletop:
      template: linear
      x: step
      y:
        metrics/train/tabletop/constrained-0.csv: floor_frac
        metrics/train/tabletop/constrained-1.csv: floor_frac
        metrics/train/tabletop/constrained-2.csv: floor_frac
  - train_grad_norm_tabletop:
      template: linear
      x: step
      y:
        metrics/train/tabletop/vanilla-0.csv: grad_norm
        metrics/train/tabletop/vanilla-1.csv: grad_norm
        metrics/train/tabletop/vanilla-2.csv: grad_norm
        metrics/train/tabletop/constrained-0.csv: grad_norm
        metrics/train/tabletop/constrained-1.csv: grad_norm
        metrics/train/tabletop/constrained-2.csv: grad_norm
  - train_loss_twocar:
      template: linear
      x: step
      y:
        metrics/train/twocar/vanilla-0.csv: loss
        metrics/train/twocar/vanilla-1.csv: loss
        metrics/train/twocar/vanilla-2.csv: loss
        metrics/train/twocar/constrained-0.csv: loss
        metrics/train/twocar/constrained-1.csv: loss
        metrics/train/twocar/constrained-2.csv: loss
  - train_l_diff_twocar:
      template: linear
      x: step
      y:
        metrics/train/twocar/vanilla-0.csv: l_diff
        metrics/train/twocar/vanilla-1.csv: l_diff
        metrics/train/twocar/vanilla-2.csv: l_diff
        metrics/train/twocar/constrained-0.csv: l_diff
        metrics/train/twocar/constrained-1.csv: l_diff
        metrics/train/twocar/constrained-2.csv: l_diff
  - train_l_vio_twocar:
      template: linear
      x: step
      y:
        metrics/train/twocar/constrained-0.csv: l_vio
        metrics/train/twocar/constrained-1.csv: l_vio
        metrics/train/twocar/constrained-2.csv: l_vio
  - train_ratio_mean_twocar:
      template: linear
      x: step
      y:
        metrics/train/twocar/constrained-0.csv: ratio_mean
        metrics/train/twocar/constrained-1.csv: ratio_mean
        metrics/train/twocar/constrained-2.csv: ratio_mean
  - train_floor_frac_twocar:
      template: linear
      x: step
      y:
        metrics/train/twocar/constrained-0.csv: floor_frac
        metrics/train/twocar/constrained-1.csv: floor_frac
        metrics/train/twocar/constrained-2.csv: floor_frac
  - train_grad_norm_twocar:
      template: linear
      x: step
      y:
        metrics/train/twocar/vanilla-0.csv: grad_norm
        metrics/train/twocar/vanilla-1.csv: grad_norm
        metrics/train/twocar/vanilla-2.csv: grad_norm
        metrics/train/twocar/constrained-0.csv: grad_norm
        metrics/train/twocar/constrained-1.csv: grad_norm
        metrics/train/twocar/constrained-2.csv: grad_norm
  - train_val_loss:          # validation L_diff of the EMA weights every train.val_every epochs: what epochs are chosen on
      template: linear
      x: epoch
      y:
        metrics/train/tabletop/vanilla-0_val.csv: ema_l_diff
        metrics/train/tabletop/vanilla-1_val.csv: ema_l_diff
        metrics/train/tabletop/vanilla-2_val.csv: ema_l_diff
        metrics/train/tabletop/constrained-0_val.csv: ema_l_diff
        metrics/train/tabletop/constrained-1_val.csv: ema_l_diff
        metrics/train/tabletop/constrained-2_val.csv: ema_l_diff
        metrics/train/twocar/vanilla-0_val.csv: ema_l_diff
        metrics/train/twocar/vanilla-1_val.csv: ema_l_diff
        metrics/train/twocar/vanilla-2_val.csv: ema_l_diff
        metrics/train/twocar/constrained-0_val.csv: ema_l_diff
        metrics/train/twocar/constrained-1_val.csv: ema_l_diff
        metrics/train/twocar/constrained-2_val.csv: ema_l_diff

# The trained models in DVC's model registry (`dvc artifacts get . tabletop-constrained-seed0`). DVC has no foreach
# or matrix for artifacts (a name may interpolate ${...}, but one entry is one artifact), so these are the models of
# the default profile (problems x variants x seeds); the same files are in MLflow as models:/trajdiff-P-V@seed-S.
artifacts:
  tabletop-vanilla-seed0:
    path: models/tabletop/vanilla-0.pt
    type: model
    desc: tabletop conditional DDPM (plain DDPM loss), seed 0; weights-only torch file
    labels: [tabletop, vanilla, seed-0, ddpm, pytorch]
    meta: {problem: tabletop, variant: vanilla, seed: 0, mlflow_model: 'models:/trajdiff-tabletop-vanilla@seed-0'}
  tabletop-vanilla-seed1:
    path: models/tabletop/vanilla-1.pt
    type: model
    desc: tabletop conditional DDPM (plain DDPM loss), seed 1; weights-only torch file
    labels: [tabletop, vanilla, seed-1, ddpm, pytorch]
    meta: {problem: tabletop, variant: vanilla, seed: 1, mlflow_model: 'models:/trajdiff-tabletop-vanilla@seed-1'}
  tabletop-vanilla-seed2:
    path: models/tabletop/vanilla-2.pt
    type: model
    desc: tabletop conditional DDPM (plain DDPM loss), seed 2; weights-only torch file
    labels: [tabletop, vanilla, seed-2, ddpm, pytorch]
    meta: {problem: tabletop, variant: vanilla, seed: 2, mlflow_model: 'models:/trajdiff-tabletop-vanilla@seed-2'}
  tabletop-constrained-seed0:
    path: models/tabletop/constrained-0.pt
    type: model
    desc: tabletop conditional DDPM (hybrid loss with the constraint-violation term), seed 0; weights-only torch file
    labels: [tabletop, constrained, seed-0, ddpm, pytorch]
    meta: {problem: tabletop, variant: constrained, seed: 0, mlflow_model: 'models:/trajdiff-tabletop-constrained@seed-0'}
  tabletop-constrained-seed1:
    path: models/tabletop/constrained-1.pt
    type: model
    desc: tabletop conditional DDPM (hybrid loss with the constraint-violation term), seed 1; weights-only torch file
    labels: [tabletop, constrained, seed-1, ddpm, pytorch]
    meta: {problem: tabletop, variant: constrained, seed: 1, mlflow_model: 'models:/trajdiff-tabletop-constrained@seed-1'}
  tabletop-constrained-seed2:
    path: models/tabletop/constrained-2.pt
    type: model
    desc: tabletop conditional DDPM (hybrid loss with the constraint-violation term), seed 2; weights-only torch file
    labels: [tabletop, constrained, seed-2, ddpm, pytorch]
    meta: {problem: tabletop, variant: constrained, seed: 2, mlflow_model: 'models:/trajdiff-tabletop-constrained@seed-2'}
  twocar-vanilla-seed0:
    path: models/twocar/vanilla-0.pt
    type: model
    desc: twocar conditional DDPM (plain DDPM loss), seed 0; weights-only torch file
    labels: [twocar, vanilla, seed-0, ddpm, pytorch]
    meta: {problem: twocar, variant: vanilla, seed: 0, mlflow_model: 'models:/trajdiff-twocar-vanilla@seed-0'}
  twocar-vanilla-seed1:
    path: models/twocar/vanilla-1.pt
    type: model
    desc: twocar conditional DDPM (plain DDPM loss), seed 1; weights-only torch file
    labels: [twocar, vanilla, seed-1, ddpm, pytorch]
    meta: {problem: twocar, variant: vanilla, seed: 1, mlflow_model: 'models:/trajdiff-twocar-vanilla@seed-1'}
  twocar-vanilla-seed2:
    path: models/twocar/vanilla-2.pt
    type: model
    desc: twocar conditional DDPM (plain DDPM loss), seed 2; weights-only torch file
    labels: [twocar, vanilla, seed-2, ddpm, pytorch]
    meta: {problem: twocar, variant: vanilla, seed: 2, mlflow_model: 'models:/trajdiff-twocar-vanilla@seed-2'}
  twocar-constrained-seed0:
    path: models/twocar/constrained-0.pt
    type: model
    desc: twocar conditional DDPM (hybrid loss with the constraint-violation term), seed 0; weights-only torch file
    labels: [twocar, constrained, seed-0, ddpm, pytorch]
    meta: {problem: twocar, variant: constrained, seed: 0, mlflow_model: 'models:/trajdiff-twocar-constrained@seed-0'}
  twocar-constrained-seed1:
    path: models/twocar/constrained-1.pt
    type: model
    desc: twocar conditional DDPM (hybrid loss with the constraint-violation term), seed 1; weights-only torch file
    labels: [twocar, constrained, seed-1, ddpm, pytorch]
    meta: {problem: twocar, variant: constrained, seed: 1, mlflow_model: 'models:/trajdiff-twocar-constrained@seed-1'}
  twocar-constrained-seed2:
    path: models/twocar/constrained-2.pt
    type: model
    desc: twocar conditional DDPM (hybrid loss with the constraint-violation term), seed 2; weights-only torch file
    labels: [twocar, constrained, seed-2, ddpm, pytorch]
    meta: {problem: twocar, variant: constrained, seed: 2, mlflow_model: 'models:/trajdiff-twocar-constrained@seed-2'}
