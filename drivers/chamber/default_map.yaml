# Register map of the trackbench emulated chamber PLC (and the template for a real one).
#
# All signals are holding registers: read with function 3, written with function 16.
# Addresses are 0-based protocol addresses (register 40001 in the old "4xxxx" notation is 0).
# Engineering value = raw * scale + offset, in `unit`. 32-bit types span two registers; `word_order`
# says which comes first: big = high word at the lower address (Modicon convention), little = low
# word first. Bytes inside a register are always big-endian (Modbus).
#
# kind: number (scaled, range-checked), switch (0/1), enum (codes named in `states`),
#       bits (a word whose set bits are named in `bits`), counter (a raw integer that wraps).
name: trackbench emulated chamber
word_order: big
signals:
  # --- set-points (read/write) ---
  - {name: temperature_setpoint, address: 0, type: int16, scale: 0.1, unit: degC,
     min: -70.0, max: 180.0, access: rw}
  - {name: humidity_setpoint, address: 1, type: uint16, scale: 0.1, unit: "%",
     min: 0.0, max: 98.0, access: rw}
  - {name: salt_spray, address: 2, type: uint16, kind: switch, access: rw}
  - {name: sand_dust, address: 3, type: uint16, kind: switch, access: rw}
  - {name: run, address: 4, type: uint16, kind: switch, access: rw}
  # --- read-backs (read only) ---
  - {name: temperature, address: 10, type: float32, unit: degC, min: -90.0, max: 200.0,
     access: r}
  - {name: humidity, address: 12, type: float32, unit: "%", min: 0.0, max: 100.0, access: r}
  - name: state
    address: 14
    type: uint16
    kind: enum
    access: r
    states: {0: stopped, 1: running, 2: alarm, 3: fault}
  - name: alarms
    address: 15
    type: uint16
    kind: bits
    access: r
    bits: {0: over_temperature, 1: door_open, 2: plc_fault, 3: water_low, 4: compressor_fault}
  - {name: heartbeat, address: 16, type: uint16, kind: counter, access: r}
