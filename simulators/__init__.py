"""rlguard: simulators."""
