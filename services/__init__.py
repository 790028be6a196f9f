"""rlguard: services."""
