"""Field flights: live adapters (RPLIDAR over serial, MAVLink telemetry), geodesy, MCAP record/replay,
importers of recorded data, scan-to-map alignment and the georeferencing error model."""
