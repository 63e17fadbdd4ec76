"""The photostereo command line (installed as photostereo.cli)."""
