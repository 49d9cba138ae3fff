# Self-Reference on. Every key, its default and valid values: selfref/schema.py (SRConfig);
# every key can be overridden, e.g. sr.mode=nn sr.k=5.
defaults:
  - schema
  - _self_

enabled: true
