import os

# the CLI turns on the persistent compilation cache; tests run without it (test_cache
# sets its own folder)
os.environ.setdefault("JAXSAM_CACHE_DIR", "off")

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

import jaxsam  # noqa: E402,F401  (enables x64 too)
