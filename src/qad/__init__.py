"""qad: Query, Align, and Distill for efficient vision-and-language navigation."""

__version__ = "0.1.0"
