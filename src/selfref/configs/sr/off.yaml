# No Self-Reference (the default). The keys of sr/on.yaml stay overridable.
defaults:
  - "on"
  - _self_

enabled: false
