"""What a run leaves behind: the cycle ring and its files, event logs, metrics and figures."""
