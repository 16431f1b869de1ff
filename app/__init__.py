"""touchreg command line and app layer."""
