"""The vision daemon (§3.4, §5): overhead camera → recognised obstacles → BLOCKED units.

Modules: `config` (TOML), `pipeline` (low-level vision and features), `templates`
(recognition and models), `armmask`, `tracker` (movement, debounce), `core` (per-frame
logic), `dataproc` (the Data Processor), `sources` (bus, VideoCapture, folder), `app`
(the daemon), `cli` (`workcell vision`, `vision learn`, `detect`).
"""
