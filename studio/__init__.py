"""Neural Deferred Shading studio: multi-view mesh reconstruction with a neural shader."""

__version__ = "0.1.0"
