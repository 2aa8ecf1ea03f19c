"""The CAN boundary: DBC loading, frame <-> signal coding, E2E protection, SI conversion.

Modules (imported explicitly; this package imports nothing, so ``vtms_ecu.canio.faults`` stays
free of cantools for supervision):

* :mod:`.dbc`     load and validate the DBC contract (``load_database``, ``default_dbc_path``);
* :mod:`.e2e`     AUTOSAR E2E profile 1 protector and checker (``E2EProtector``, ``E2EChecker``);
* :mod:`.codec`   ``InputDecoder``, ``FrameEncoder``, ``make_encoder``, ``Decoded``, ``EncodeError``
* :mod:`.si`      DBC units <-> SI units (``si_inputs``, ``to_dbc``);
* :mod:`.units`   unit constants and the glossary of SI names;
* :mod:`.faults`  ``FaultFlag``, ``Qualifier``, ``ServiceMode``.

This layer never imports the model nor a clock: time comes in as ``t_ns`` with each frame.
"""
