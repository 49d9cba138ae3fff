# No Self-Reference (the default). The keys of selfref/schema.py's SRConfig stay overridable.
defaults:
  - schema
  - _self_

enabled: false
