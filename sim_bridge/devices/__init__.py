"""The virtual chips: the device side of the HAL, answering from a truth source.

``bus.VirtualI2cBus`` and ``uart.UartLink`` are the wires (an I2C bus, a UART line with byte
timing); ``ms5611``, ``ist8310`` and ``neo_m8`` are the chips on the ESP32's buses and
``mpu6000`` the flight controller's IMU; ``rig.SensorRig`` puts the ESP32's three on their
wires; ``sensor_models`` are the value-level sensors of the thesis's Simulink model
(``--sensors truth`` / ``noisy``). A chip shares its name with the driver that talks to it
(``firmware_ref/drivers/``) and nothing else: the driver knows the datasheet from the host
side, the device from the chip side.
"""
