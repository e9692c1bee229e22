"""colmask-example: a minimal third-party colmask plugin (docs/writing-plugins.md)."""
