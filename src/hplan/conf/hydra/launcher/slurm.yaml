# @package hydra.launcher
# `hplan sweep hydra/launcher=slurm ...` on a SLURM cluster, one job per combination of the sweep's overrides, e.g.
# `hplan sweep hydra/launcher=slurm eval.num_shards=16 "eval.shard=range(16)" planner=hindsight,no_adapter`.
# Needs `pip install -e '.[cluster]'` (hydra-submitit-launcher). Every setting can be overridden on the command
# line (`hydra.launcher.partition=gpu hydra.launcher.timeout_min=600`); tests/test_slurm.py runs these values on
# the one-node cluster of scripts/slurm-up.
defaults:
  - submitit_slurm
partition: null     # the cluster's default partition
timeout_min: 240    # a job's time limit: a 1/16 shard of a split with gpt-4-turbo takes well under an hour
cpus_per_task: 1    # one eval is one asyncio process: its LLM calls wait on the network or on one core (offline)
mem_gb: 4           # an eval peaks well under 1 GB (the sentence encoder and the split's episodes)
nodes: 1
tasks_per_node: 1
array_parallelism: 32
