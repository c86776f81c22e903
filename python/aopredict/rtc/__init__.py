"""The real-time system around the C++ core: shared-memory tools, trainer, plant (docs/rtc.md)."""
