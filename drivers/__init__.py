"""Device drivers: everything that touches hardware (or simulates it), behind drivers.base."""
