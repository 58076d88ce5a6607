# LLM-Planner-style baseline: kNN examples, a whole plan at once, re-plan when a sub-goal fails.
# planner.step_instructions=true adds the annotation's step-by-step instructions (the paper's "low inst." rows).
_target_: hplan.planner.llm_planner.LLMPlanner
name: llm_planner
replan: true
step_instructions: false
k_actor: 9
max_planning_steps: 30
