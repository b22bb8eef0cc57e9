"""FAVLA: a force-adaptive fast-slow vision-language-action model in JAX."""

__version__ = "0.1.0"
