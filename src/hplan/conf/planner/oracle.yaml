# The expert rollout as type-level sub-goals: the executor's ceiling (equals `hplan replay --plan expert-types`).
name: oracle
kind: oracle
adapter: false
hindsight: false
