"""Subcommands of `hydra-db`; shared option handling lives in common.py."""
