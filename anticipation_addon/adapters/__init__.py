"""Thin Blender adapters: read armatures and actions into :mod:`..core` data, write results back."""
