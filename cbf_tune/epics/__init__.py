"""EPICS Channel Access: tune a real machine with Safe ES, and a soft IOC to test it."""
