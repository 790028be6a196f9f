"""Guarded environments for training libraries' loops (optional extras: `rlguard[sb3]`)."""
