"""Synthetic bodies: a primitive body model, a depth + part-label renderer, a sensor model."""
