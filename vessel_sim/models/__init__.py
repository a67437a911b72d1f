"""Vessel models."""
