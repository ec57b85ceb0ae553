"""Everything about cqlog, the log of what crossed the HAL (``docs/cqlog.md``).

``cqlog`` (the format: events, writer, reader), ``recording`` (the HAL wrappers that write a
log), ``replay`` (the HAL that plays one back and checks the firmware's writes), ``decode``
(passive decoding, chip by chip), ``rerun`` (our drivers, or the whole firmware, run again on
a log), ``digest`` (digests that compare runs bit for bit), ``capture`` (a raw receiver or FC
byte capture, decoded with ``protocol``'s parsers).
"""
