"""uaq-monitor."""
