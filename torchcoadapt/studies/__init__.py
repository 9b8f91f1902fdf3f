"""What the apps that study runs share: learning curves and the person's-clock theory."""
