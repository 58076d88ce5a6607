# The world episodes run in: ALFRED's scenes rebuilt in the symbolic executor (settings: `executor`).
_target_: hplan.sim.environment.SymbolicEnvironment
root: ${data.root}
executor: ${executor}
