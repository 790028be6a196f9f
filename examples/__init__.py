"""Worked examples of guarding an agent with rlguard."""
