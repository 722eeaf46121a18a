"""The ``pheno`` command line: parses, calls the library, reports. Nothing else lives here."""
