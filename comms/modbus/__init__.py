"""The Modbus outstation (TCP server and RTU slave): link.py. The register map itself is data in
comms/register_map.py."""
