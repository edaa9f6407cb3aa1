# problems -> data -> gt curves -> models -> samples -> tables -> report
stages:
  generate:
    foreach: ${problems}
    do:
      cmd: python stages/generate.py --problem ${item}
      deps:
        - stages/generate.py
        - src/trajdiff/problems
        - src/trajdiff/generate.py
        - src/trajdiff/solve.py
      params:
        - problem.${item}
        - generate.${item}
        - solver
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
        - src/trajdiff/gt_violation.py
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

  train:                      # one model per (problem, trained arm, seed); the arm's loss is params loss.<arm>
    matrix:
      problem: ${problems}
      variant: ${variants}
      seed: ${seeds}
    cmd: python stages/train.py --problem ${item.problem} --variant ${item.variant} --seed ${item.seed}
    deps:
      - stages/train.py
      - src/trajdiff/diffusion
      - src/trajdiff/models.py
      - src/trajdiff/problems
      - data/${item.problem}
      - gt/${item.problem}/curve.parquet
    params:
      - model
      - train
      - loss.${item.variant}
      - runtime
      - problem.${item.problem}
    outs:
      - models/${item.problem}/${item.variant}-${item.seed}.pt
      - plots/train/${item.problem}-${item.variant}-${item.seed}.png
      - metrics/train/${item.problem}-${item.variant}-${item.seed}.json:
          cache: false
    plots:
      - plots/train/${item.problem}-${item.variant}-${item.seed}.csv:
          x: step
          y: l_diff
          cache: false

  register:                   # each model into the MLflow Model Registry (the .pt file stays the source of truth)
    matrix:
      problem: ${problems}
      variant: ${variants}
      seed: ${seeds}
    cmd: python stages/register.py --problem ${item.problem} --variant ${item.variant} --seed ${item.seed}
    deps:
      - stages/register.py
      - src/trajdiff/tracking.py
      - src/trajdiff/models.py
      - src/trajdiff/sampler.py
      - models/${item.problem}/${item.variant}-${item.seed}.pt
    params:
      - generate.${item.problem}.seed
      - profile
    outs:
      - metrics/register/${item.problem}-${item.variant}-${item.seed}.json:   # name, version, alias, run
          cache: false

  sample:                     # split val decides recipes; split test is reported (spec §6)
    matrix:
      problem: ${problems}
      variant: ${variants}
      seed: ${seeds}
      split: [val, test]
    cmd: >-
      python stages/sample.py --problem ${item.problem} --method ${item.variant} --seed ${item.seed}
      --split ${item.split}
    deps:
      - stages/sample.py
      - src/trajdiff/sampler.py
      - src/trajdiff/splits.py
      - src/trajdiff/diffusion/sampling.py
      - src/trajdiff/diffusion/losses.py      # cfg_combine, the noise draws
      - src/trajdiff/diffusion/schedule.py
      - src/trajdiff/diffusion/precision.py
      - src/trajdiff/diffusion/denoiser.py
      - src/trajdiff/models.py
      - src/trajdiff/problems
      - data/${item.problem}/problems.parquet
      - models/${item.problem}/${item.variant}-${item.seed}.pt
    params:
      - sampling.guidance.${item.problem}
      - sampling.rescale
      - sampling.sampler
      - sampling.ddim_steps
      - sampling.use_ema
      - sampling.batch_size
      - sampling.seed
      - sampling.precision
      - sample_sizes.${item.problem}
      - generate.${item.problem}.seed
      - problem.${item.problem}
      - runtime
    outs:
      - samples/${item.split}/${item.problem}/${item.variant}-${item.seed}.parquet
      - metrics/sample/${item.split}/${item.problem}/${item.variant}-${item.seed}.json:
          cache: false

  sample_uniform:
    matrix:
      problem: ${problems}
      split: [val, test]
    cmd: python stages/sample.py --problem ${item.problem} --method uniform --split ${item.split}
    deps:
      - stages/sample.py
      - src/trajdiff/sampler.py
      - src/trajdiff/splits.py
      - src/trajdiff/problems
      - data/${item.problem}/problems.parquet
      - data/${item.problem}/normalisation.json
    params:
      - sampling.seed
      - seeds
      - sample_sizes.${item.problem}
      - generate.${item.problem}.seed
      - problem.${item.problem}
    outs:
      - samples/${item.split}/${item.problem}/uniform.parquet
      - metrics/sample/${item.split}/${item.problem}/uniform.json:
          cache: false

  project:                    # the sampling-time arms <arm>_proj: terminal projection of each raw sample
    matrix:
      problem: ${problems}
      variant: ${variants}
      seed: ${seeds}
      split: [val, test]
    cmd: >-
      python stages/project.py --problem ${item.problem} --arm ${item.variant} --seed ${item.seed}
      --split ${item.split}
    deps:
      - stages/project.py
      - src/trajdiff/projection.py
      - src/trajdiff/models.py            # load_normaliser
      - src/trajdiff/sampler.py
      - src/trajdiff/splits.py
      - src/trajdiff/problems
      - data/${item.problem}/problems.parquet
      - data/${item.problem}/normalisation.json
      - samples/${item.split}/${item.problem}/${item.variant}-${item.seed}.parquet
      - metrics/sample/${item.split}/${item.problem}/${item.variant}-${item.seed}.json
    params:
      - projection
      - sample_sizes.${item.problem}
      - generate.${item.problem}.seed
      - problem.${item.problem}
      - runtime
    outs:
      - samples/${item.split}/${item.problem}/${item.variant}_proj-${item.seed}.parquet
      - metrics/sample/${item.split}/${item.problem}/${item.variant}_proj-${item.seed}.json:
          cache: false

  project_uniform:
    matrix:
      problem: ${problems}
      split: [val, test]
    cmd: python stages/project.py --problem ${item.problem} --arm uniform --split ${item.split}
    deps:
      - stages/project.py
      - src/trajdiff/projection.py
      - src/trajdiff/models.py            # load_normaliser
      - src/trajdiff/sampler.py
      - src/trajdiff/splits.py
      - src/trajdiff/problems
      - data/${item.problem}/problems.parquet
      - data/${item.problem}/normalisation.json
      - samples/${item.split}/${item.problem}/uniform.parquet
      - metrics/sample/${item.split}/${item.problem}/uniform.json
    params:
      - projection
      - sample_sizes.${item.problem}
      - generate.${item.problem}.seed
      - problem.${item.problem}
      - runtime
    outs:
      - samples/${item.split}/${item.problem}/uniform_proj.parquet
      - metrics/sample/${item.split}/${item.problem}/uniform_proj.json:
          cache: false

  warmstart:                  # Table 2: test problems, all methods' solves interleaved
    foreach: ${problems}
    do:
      cmd: python stages/warmstart.py --problem ${item}
      deps:
        - stages/warmstart.py
        - src/trajdiff/arms.py
        - src/trajdiff/warmstart.py
        - src/trajdiff/solve.py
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
      metrics:
        - metrics/warmstart/${item}.json:
            cache: false

  evaluate:                   # Table 1 of one split, two-level paired bootstraps
    matrix:
      problem: ${problems}
      split: [val, test]
    cmd: python stages/evaluate.py --problem ${item.problem} --split ${item.split}
    deps:
      - stages/evaluate.py
      - src/trajdiff/arms.py
      - src/trajdiff/evaluate.py
      - src/trajdiff/figures.py
      - src/trajdiff/splits.py
      - samples/${item.split}/${item.problem}
      - data/${item.problem}/attempts.parquet      # best known objective of each solved problem
      - src/trajdiff/warmstart.py                  # best_known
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
      - src/trajdiff/report.py
      - src/trajdiff/report_sampling.py
      - src/trajdiff/figures.py
      - src/trajdiff/evaluate.py
      - tables
      - gt
      - samples/test
      - metrics/sample/test        # the projection's cost and moves per sample
      - data
    params:
      - problems
      - variants
      - seeds
      - profile
      - evaluate
      - solver.method
      - projection
    outs:
      - reports/report.md
      - reports/figures
      - reports/summary.json:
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
        tables/val/tabletop/violation_log10_quantiles.csv: [constrained, vanilla, uniform, constrained_proj, uniform_proj]
        tables/val/twocar/violation_log10_quantiles.csv: [constrained, vanilla, uniform, constrained_proj, uniform_proj]
        tables/test/tabletop/violation_log10_quantiles.csv: [constrained, vanilla, uniform, constrained_proj, uniform_proj]
        tables/test/twocar/violation_log10_quantiles.csv: [constrained, vanilla, uniform, constrained_proj, uniform_proj]
  - reports/figures
