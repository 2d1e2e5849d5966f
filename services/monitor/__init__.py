"""`workcell monitor`: a live web page of the cell, served on loopback (see README.md)."""

DEFAULT_PORT = 8765
"""The page's port on 127.0.0.1 unless told (here so `workcell up` needs no web imports)."""
