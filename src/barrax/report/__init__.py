"""Figures and tables for reports and the terminal."""

from . import figures, tables

__all__ = ["figures", "tables"]
