# @package _global_
# A quick end-to-end run (CI): the whole pool, 14 collection tasks, ~20 episodes per split.
collect:
  limit: 14
eval:
  limit: 20
runs_dir: runs/smoke
relabel:
  path: ${runs_dir}/hind.jsonl
