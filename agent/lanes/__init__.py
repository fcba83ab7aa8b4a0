"""Maximum-likelihood lane graphs from DSLP fields, and the global lane map (docs/method.md §9-10)."""
