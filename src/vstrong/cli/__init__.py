"""Thin command-line entry points; nothing in the library imports this package."""
