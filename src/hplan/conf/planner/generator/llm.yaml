# ψ as a prompt: the model predicts each proposal's result from the ground-truth examples.
_target_: hplan.planner.beam.LLMGenerator
