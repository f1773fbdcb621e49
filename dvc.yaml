# softpipe pipeline: ingest -> estimate -> evaluate -> report, over every folder in datasets/raw.
# Each stage calls `softpipe batch <stage>`, which skips trials whose inputs, params and code are
# unchanged (outputs persist between runs), records failed trials in failed.json, and removes the
# outputs of trial folders that were deleted. See docs/dvc.md.
stages:
  ingest:
    cmd: softpipe batch ingest datasets/raw --out datasets/interim --params params.yaml
    deps:
      - datasets/raw
      - pipeline/softpipe
    params:
      - ingest
    outs:
      - datasets/interim:
          persist: true
          cache: false
  estimate:
    cmd: softpipe batch estimate datasets/interim --out datasets/processed --params params.yaml
    deps:
      - datasets/interim
      - datasets/raw
      - pipeline/softpipe
    params:
      - estimate
    outs:
      - datasets/processed:
          persist: true
          cache: false
  evaluate:
    cmd: >-
      softpipe batch evaluate datasets/processed --interim datasets/interim
      --out reports/trials --params params.yaml
    deps:
      - datasets/processed
      - datasets/interim
      - pipeline/softpipe
    params:
      - evaluate
    outs:
      - reports/trials:
          persist: true
          cache: false
  report:
    cmd: softpipe report reports/trials --out reports --params params.yaml
    deps:
      - reports/trials
      - pipeline/softpipe
    params:
      - report
    outs:
      - reports/index.html:
          cache: false
      - reports/report.pdf:
          cache: false
      - reports/summary.csv:
          cache: false
      - reports/summary.md:
          cache: false
      - reports/aggregates.csv:
          cache: false
      - reports/aggregates.md:
          cache: false
    metrics:
      - reports/summary.json:
          cache: false
plots:
  - camera position error over time:
      template: linear
      x: t_s
      y:
        reports/plots/errors.csv: [e_t_slam_mm, e_t_projected_mm]
