"""The operator pendant: a Textual app on the terminal (``armreg console``) or a browser."""
