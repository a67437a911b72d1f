"""fleet-fdi fleet simulator: vessels, controllers, grid-partitioned local filters, faults."""
