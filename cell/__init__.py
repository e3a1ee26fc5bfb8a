"""monopick cell core: config, bus, messages, vision, planning and the processes."""

__version__ = "0.1.0"
