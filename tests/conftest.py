from softpeg_jax.platform import configure_xla_cpu

configure_xla_cpu()  # before any JAX computation: see softpeg_jax/platform.py

import jax

jax.config.update("jax_enable_x64", True)
