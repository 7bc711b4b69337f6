"""pyserial URL handlers of isptrack (``serial.protocol_handler_packages`` includes this package)."""
