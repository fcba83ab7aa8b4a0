"""The shared core every dslp process imports: errors, config loading, the bus session, process helpers, CLI helpers."""
