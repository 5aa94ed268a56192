"""jax4wis: batched, differentiable four-wheel independent steering and driving in JAX."""

__version__ = "0.1.0"
