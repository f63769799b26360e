"""Pure geometry functions (numpy and torch), shapes documented in each docstring."""
