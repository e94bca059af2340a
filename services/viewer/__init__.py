"""The Rerun viewer of the synchronised twin (`python -m services.viewer --help`)."""
