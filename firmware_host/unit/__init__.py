"""The unit process (docs/architecture.md §2): daemon, processing (perception + policy), models
loader, camera sources, IO board, sd_notify, health, snapshot annotation. Nothing here parses a
command line; the subcommands in firmware_host/commands/ do."""
