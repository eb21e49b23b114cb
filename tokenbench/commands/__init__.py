"""CLI sub-commands: one module per command, each exposing `register(subparsers)`.

`register` adds its parser and sets `func` (called with the parsed args, returns an exit code).
`tokenbench.cli` discovers the modules here, so adding a command touches no other file.
"""
