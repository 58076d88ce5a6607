"""hplan: the Hindsight Planner on ALFRED, with a symbolic executor standing in for HLSM's controller.

The Python API is the CLI's: `hplan.config.compose` makes a config, the stages in `hplan.stages` run on it,
and their artifacts (JSONL records, metrics.json) are read back with `hplan.artifacts`; see the README.
"""

import os

__version__ = "0.1.0"

# hplan draws its own progress (rich); Hugging Face's tqdm bars (transformers' "Loading weights" as the
# sentence encoder loads) would interleave with it. Their switch is read once, when huggingface_hub is first
# imported, which is after this: the sentence encoder is imported on first use.
os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")
# litellm reads its price table from its own package, never from the network (there may be none), whoever
# imports it first (hplan.llm.backends, hplan.estimate, or a launcher's job).
os.environ.setdefault("LITELLM_LOCAL_MODEL_COST_MAP", "True")
