#!/usr/bin/env bash
# Build CKM_Client.jar (the "CKM Localize" plugin) with javac against ImageJ 1.x's ij.jar.
# Usage: clients/fiji/build.sh [IJ_JAR]   (default: $IJ_JAR or Debian's /usr/share/java/ij.jar)
# Output: clients/fiji/build/CKM_Client.jar — copy it into Fiji.app/plugins/ (or ImageJ/plugins/).
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
ij="${1:-${IJ_JAR:-/usr/share/java/ij.jar}}"
[ -f "$ij" ] || { echo "ij.jar not found at $ij (apt-get install imagej, or pass its path)" >&2; exit 1; }
rm -rf "$here/build/classes"
mkdir -p "$here/build/classes"
# --release 8: runs in Fiji on Java 8 as well as on newer JVMs.
javac -nowarn -Xlint:-options --release 8 -encoding UTF-8 -cp "$ij" -d "$here/build/classes" \
    "$here"/src/*.java "$here"/src/ckm/*.java
cp "$here/plugins.config" "$here/build/classes/"
(cd "$here/build/classes" && jar cf "$here/build/CKM_Client.jar" plugins.config ./*.class ckm)
echo "$here/build/CKM_Client.jar"
