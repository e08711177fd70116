"""Environmental chamber: a PLC over Modbus TCP (pymodbus), its register map, an emulated PLC."""
