"""The live view of a running gateway from the bus alone (``eha-hil monitor``)."""
