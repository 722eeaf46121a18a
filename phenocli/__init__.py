"""phenocli: the offline toolchain of the Pheno-Robot system."""

__version__ = "0.1.0"
__all__ = ["__version__"]
