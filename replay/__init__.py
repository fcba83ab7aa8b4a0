"""dslp replay: cross-process records, the codec, the LMDB replay buffer and its daemon."""
