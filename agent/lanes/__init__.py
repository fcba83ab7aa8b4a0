"""Maximum-likelihood lane graphs from DSLP fields, and the global lane map (METHOD.md 9-10)."""
