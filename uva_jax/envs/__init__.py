"""Pure, vmappable environments (MuJoCo MJX physics, JAX rendering) and scripted experts.

Layering: this package imports nothing from ``uva_jax.models`` or ``uva_jax.data``.
"""
