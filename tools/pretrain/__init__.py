"""The pretraining recipe as one resumable command (docs/architecture.md, "Layout"): collect simulated drives,
merge them into one replay store, train the DSLP net offline with the α_IB objective, evaluate it on the
evaluation worlds, and ship it into the package as the prior the agent starts from when it beats the shipped one.

    python -m tools.pretrain run [--cache DIR] [--hours H] [--target-samples N] [--commit]
    python -m tools.pretrain status [--cache DIR]

`run` is one chunk of at most H hours (chunk.py) that ends evaluated and, when better, shipped. Killed at any
moment, the next `run` with the cache directory resumes: the state lives in DIR/state.json, written
atomically; a drive without its summary.json is driven again; training resumes from the newest checkpoint.
On a fresh machine (an empty cache) the chunk continues the shipped prior's lineage (lineage.py): its towns,
totals and weights.
"""
