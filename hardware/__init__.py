"""The real rig: Dynamixel bus, real backend, rig check, and a virtual rig that speaks the wire protocol.

    hardware.control_table   XL-320 / XL330-M077 control tables (the one place for addresses)
    hardware.protocol        Protocol 2.0 packets: CRC, byte stuffing, encode/decode
    hardware.config          BusConfig: port, baud, recovery and LED settings
    hardware.bus             the bus client over dynamixel_sdk, faults as exceptions
    hardware.backend         DynamixelBackend, backend "real" (twin.make_env(..., backend="real"))
    hardware.fault_log       faults.csv
    hardware.operator        manual mode (continue / reboot / home / quit)
    hardware.rigcheck        `gripper-twin rig-check`
    hardware.virtual         the virtual rig on a pseudo-terminal (`gripper-twin virtual-rig`)
    hardware.virtual.process that command as a process of its own, for benchmarks and end-to-end tests
"""
