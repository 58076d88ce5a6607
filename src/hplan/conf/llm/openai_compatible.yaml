# Any OpenAI-compatible endpoint (vLLM, llama.cpp server, a gateway); set model and api_base to yours.
name: openai_compatible
backend:                    # the backend component: a class's from_config, built with this config
  _target_: hplan.llm.backends.LiteLLMBackend.from_config
  _partial_: true
# A key, if the endpoint wants one, comes from $OPENAI_API_KEY only.
model: openai/my-model
api_base: http://127.0.0.1:8000/v1
timeout_s: 120.0
max_retries: 6
backoff_s: 1.0            # seconds before the first retry (doubling, jittered) when the server names no Retry-After
concurrency: 8
max_cost_usd: null          # needs the prices below (litellm has none for a custom model)
price_in_per_mtok: null     # USD per million prompt tokens (e.g. 0.2); with both set, a budget works
price_out_per_mtok: null    # USD per million completion tokens
cache_path: data/cache/llm/openai_compatible.sqlite
cache_sampled: false
temperature: 0.0
