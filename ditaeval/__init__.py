"""ditaeval: train, evaluate and explain object-navigation agents that learn when to stop."""

__version__ = "0.1.0"
