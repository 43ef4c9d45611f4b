"""The ``refpose`` command line (click). One thin module per subcommand."""
