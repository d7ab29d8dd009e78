"""One module per stage: the file-system boundary over `pipeline`. The typer CLI sits on top."""
