"""A simulated EtherCAT network: subdevice emulators answering a real master on a raw socket.

* :mod:`sim_bus.ecat.datagram` — the EtherCAT frame and datagram codec (ethertype 0x88A4);
* :mod:`sim_bus.ecat.esc` — one EtherCAT subdevice controller: registers, SII EEPROM, AL state
  machine, SyncManagers, FMMUs, the CoE mailbox (SDO server, emergencies);
* :mod:`sim_bus.ecat.network` — the line of subdevices (addressing and working-counter rules),
  the CiA 402 drives and the strain-gauge DAQ over the simulated arm, the AF_PACKET server.

It never imports the daemon: it only sees frames.
"""
