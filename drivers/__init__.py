"""trackbench drivers: every byte that crosses a bus and every model of hardware."""
