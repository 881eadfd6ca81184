"""The Modbus outstation (TCP server and RTU slave), split along pymodbus' seams: link.py (life
cycle and serving: ``ModbusLink``), image.py (the register image, pure), access.py (unlock,
lockout, acknowledge), pymodbus_fixes.py (request handling and corrected pymodbus behaviours).
The register map itself is data in comms/register_map.py."""
