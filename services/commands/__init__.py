"""Sub-commands of the `rlguard` CLI, one module each (see `services.cli`)."""
