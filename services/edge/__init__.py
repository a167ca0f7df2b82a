"""OPC UA at the plant's edge: the simulated plant served as an OPC UA server (:mod:`.plant_server`), and the edge
that feeds a run from an OPC UA server's nodes (:mod:`.opcua`); asyncua's parts they share (:mod:`.ua`)."""
