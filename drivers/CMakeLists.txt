# surfgrind::drivers — the cell link (Modbus, CAN, loopback fakes). Filled by the cell-link issue.
