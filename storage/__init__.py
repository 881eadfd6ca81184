"""What the unit and its tools keep on disk, beside pipeline/: the recording format
(recording.py, docs/recording.md) and the one crash-safe file write (atomic_file.py). Imports
only pipeline; sim, comms, models and firmware_host all use it."""
