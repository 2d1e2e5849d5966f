"""`workcell record` / `workcell replay`: the cell's traffic as MCAP, and back (see README.md)."""
