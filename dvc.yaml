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
      metrics:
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
        - data/${item}
      params:
        - gt_violation
        - model.diffusion_steps
      outs:
        - gt/${item}/curve.parquet
        - gt/${item}/curve.png
        - gt/${item}/corruption.png
      plots:
        - gt/${item}/curve.csv:
            x: t
            y: mean
            cache: false
      metrics:
        - metrics/gt_violation/${item}.json:
            cache: false
