"""Results bundles: finished sweeps carried from one instance to another (docs/results.md).

* `format`: the file, a ZIP archive of a manifest and a payload, with its format version and the
  payload's sha256; reading it names the first fault it finds (`BundleError`);
* `content`: what the payload holds at this format version, validated before anything is stored;
* `export`: a bundle made from this instance's finished sweeps (the database and MLflow);
* `store`: importing a bundle as read-only sweeps (one transaction: all or nothing), listing,
  removing, and the imported runs' metric histories the results pages read;
* `commands`: ``condt results export|import|list|remove`` on $CONDT_HOME, without a server.
"""
