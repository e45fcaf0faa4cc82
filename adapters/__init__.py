"""BMS adapters behind one small protocol (see :mod:`adapters.base`).

Owns the building side: the protocol the control loop depends on and its reading / command
dataclasses (``base``), the adapter configuration types (``AdapterConfig``, ``AdapterZone``,
``AdapterSite``, each adapter's options and point map), the EnergyPlus simulated building
(``energyplus/``), BACnet/IP (``bacnet/``), fault injection for drills (``faults``) and the factory
that builds the adapter a site names (``factory``). It may import the standard library, pydantic,
numpy and the protocol libraries (pyenergyplus, bacpypes3); never ``service`` or ``policies``.
"""
