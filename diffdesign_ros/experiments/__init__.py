"""Experiments over the methods: the design-efficiency study and its records and reports."""
