"""Sub-commands of the `rlguard` CLI, one module each (see `rlguard.services.cli`)."""
