"""rlguard: monitor."""
