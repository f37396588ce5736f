"""Shared pytest set-up. Helpers live in importable modules (e.g. ``toolcheck``), not here."""
