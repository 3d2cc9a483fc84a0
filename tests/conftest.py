import jax

# The accuracy bars (1e-6 on u, 1e-9 on row violations) are float64 bars.
jax.config.update("jax_enable_x64", True)
