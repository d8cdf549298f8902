"""SYN: the embedded synthetic world, written in exactly the real dataset-root formats."""
