"""One-shot commands behind ``apprentice COMMAND``: they run, print and exit."""
