"""Forensic braking workbench library."""
