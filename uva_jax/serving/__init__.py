"""Serving and export of trained UVA policies.

* :mod:`uva_jax.serving.policy`: in-process ``Policy`` (one jitted program per batch size: uint8
  frames -> VAE -> trunk -> action diffusion -> env-unit actions), ``StreamingPolicy`` (robot loop,
  caches history-frame latents) and ``enable_compilation_cache``.
* :mod:`uva_jax.serving.export`: ``export_policy`` / ``export_checkpoint`` -> a ``jax.export``
  directory (``uva-export``).
* :mod:`uva_jax.serving.exported`: ``load_export`` -> ``ExportedPolicy``; imports only jax + numpy.
* :mod:`uva_jax.serving.rtc`: ``RTCPolicy``, real-time chunking (the next chunk inpainted towards
  the actions executed during its inference; ``uva-serve --rtc-delay``).
* ``server`` / ``client`` / ``msgpack_numpy``: websocket serving (openpi protocol).

This package's ``__init__`` imports nothing, so ``uva_jax.serving.exported`` and the client stay light.
"""
