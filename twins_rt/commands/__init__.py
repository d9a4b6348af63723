"""Sub-commands of ``twins-rt``: every public module here is one command (see ``twins_rt.cli``)."""
