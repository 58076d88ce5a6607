# The paper's planner LLM through OpenAI; the key comes from $OPENAI_API_KEY only.
name: gpt-4-turbo
backend:                    # the backend component: a class's from_config, built with this config
  _target_: hplan.llm.backends.LiteLLMBackend.from_config
  _partial_: true
model: gpt-4-turbo
api_base: null
timeout_s: 60.0
max_retries: 6
backoff_s: 1.0            # seconds before the first retry (doubling, jittered) when the server names no Retry-After
concurrency: 8
max_cost_usd: 50.0          # the run stops cleanly once this much is spent; a rerun resumes from the cache
price_in_per_mtok: null     # null: litellm's price table; USD per million tokens to price it yourself
price_out_per_mtok: null
cache_path: data/cache/llm/gpt-4-turbo.sqlite
cache_sampled: false        # temperature > 0 answers are not replayed unless true
temperature: 0.0
