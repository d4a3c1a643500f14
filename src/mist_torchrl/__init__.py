"""mist-torchrl: MIST-WM (Minimal, Sufficient, Task-specific World Models) on TorchRL."""

__version__ = "0.1.0"
