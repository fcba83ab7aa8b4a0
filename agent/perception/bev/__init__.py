"""The bird's-eye-view map: world tiles, their bounded storage, and the DSLP input read from it."""
