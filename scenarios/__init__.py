"""The shipped scenes (package data, installed as stzfield/scenarios; see README.md here)."""
