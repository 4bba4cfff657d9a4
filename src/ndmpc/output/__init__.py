"""What a flight leaves behind: its record, metrics, figures and Rerun recording."""
