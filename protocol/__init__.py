"""rlguard: protocol."""
