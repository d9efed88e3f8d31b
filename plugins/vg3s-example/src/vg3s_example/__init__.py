"""Example vg3s plugin package (see ``docs/plugins.md`` in the vg3s repository)."""
