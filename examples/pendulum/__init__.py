"""Pendulum-v1 (continuous actions): collect clean -> fit -> guard a live agent -> catch noise."""
