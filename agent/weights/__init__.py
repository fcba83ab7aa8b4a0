"""Weights versions on the agent's side: the manifest record, checking a version, and fetching the newest one."""
