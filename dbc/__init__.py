"""The armreg CAN protocol database (``armreg.dbc``), shipped as package data."""
