# The default: the offline in-context backend (no LLM). Deterministic, no key, no network; every answer is
# recorded in the cache, so `hplan llm serve --cache <it>` can replay it to litellm over HTTP.
backend:                    # the backend component: a class's from_config, built with this config
  _target_: hplan.planner.offline.OfflineBackend.from_config
  _partial_: true
name: offline
model: offline
api_base: null
timeout_s: 30.0
max_retries: 0
backoff_s: 1.0            # seconds before the first retry (doubling, jittered) when the server names no Retry-After
concurrency: 1
max_cost_usd: null
price_in_per_mtok: null
price_out_per_mtok: null
cache_path: data/cache/llm/offline.sqlite
cache_sampled: false
temperature: 0.0
