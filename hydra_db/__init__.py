"""hydra-db: the Hydra String Method with a database of minima, saddles and minimum-energy paths."""

__version__ = "0.1.0"
