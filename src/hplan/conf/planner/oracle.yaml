# The expert rollout as type-level sub-goals: the executor's ceiling (equals `hplan replay --plan expert-types`).
_target_: hplan.planner.oracle.OraclePlanner
name: oracle
