# ragno study: the paper's experiments end to end at one reduced scale, then the report.
#   ragno study                          (everything: datasets, 12 runs x 3 seeds, the evaluations, the real-KITTI fit, report)
#   ragno study study.seeds=[0]          (one seed of every run)
#   ragno study out=outputs/study report=docs/results   (the defaults)
#   ragno study study=tiny out=/tmp/s    (a seconds-long run of the same machinery, for tests)
# Resumable: every finished training (runs/<name>/seed<k>/metrics.json) and evaluation
# (evals/<group>/<name>/seed<k>/eval.json, newer than its checkpoint) is kept and skipped by a rerun; a killed
# training continues from its last checkpoint; a folder without its checkpoints (studies/.gitignore) goes on
# where it stopped, training again only what a pending step needs. Each step runs as its own `ragno` process;
# its output goes to a log beside it.
defaults:
  - study: paper_cpu
  - override hydra/job_logging: stdout   # no study.log in the current folder (each step logs beside its output)
  - override hydra/help: ragno
  - _self_

out: outputs/study   # runs/, evals/, data/ and logs go here
report: docs/results # the report (README.md + figures); null = <out>/report
force: false         # rerun finished steps too
report_only: false   # true: run nothing, write the report of what is done so far (a study that goes on elsewhere)

hydra:
  run:
    dir: .
  output_subdir: null
  job:
    name: study
    chdir: false
