# Ablation: no Adapter, so the prompts carry no PDDL knowledge.
defaults:
  - hindsight
name: no_adapter
adapter: false
