#!/usr/bin/env bash
# Installs the C ABI into PREFIX: lib/libpowerbev.{so,a}, include/powerbev.{h,hpp},
# lib/pkgconfig/powerbev.pc and lib/cmake/powerbev/powerbevConfig.cmake (find_package(powerbev)).
# Usage: scripts/install-capi.sh PREFIX   (builds with `cargo build --release` first unless
# POWERBEV_NO_BUILD=1; POWERBEV_TARGET_DIR overrides target/release)
set -euo pipefail
cd "$(dirname "$0")/.."
prefix=${1:?usage: scripts/install-capi.sh PREFIX}
mkdir -p "$prefix"
prefix=$(cd "$prefix" && pwd)
[ "${POWERBEV_NO_BUILD:-0}" = 1 ] || cargo build --release --lib --quiet
tdir=${POWERBEV_TARGET_DIR:-target/release}
version=$(sed -n 's/^version = "\(.*\)"/\1/p' Cargo.toml | head -1)
# What a static link needs besides libpowerbev.a (rustc's native-static-libs on Linux/glibc).
static_libs="-lgcc_s -lutil -lrt -lpthread -lm -ldl -lc"
install -d "$prefix/lib/pkgconfig" "$prefix/lib/cmake/powerbev" "$prefix/include"
install -m 644 "$tdir/libpowerbev.so" "$tdir/libpowerbev.a" "$prefix/lib/"
install -m 644 include/powerbev.h include/powerbev.hpp "$prefix/include/"
cat > "$prefix/lib/pkgconfig/powerbev.pc" <<PC
prefix=$prefix
libdir=\${prefix}/lib
includedir=\${prefix}/include

Name: powerbev
Description: PowerBEV inference engine (camera-only BEV instance prediction), C ABI
Version: $version
Cflags: -I\${includedir}
Libs: -L\${libdir} -lpowerbev
Libs.private: $static_libs
PC
cat > "$prefix/lib/cmake/powerbev/powerbevConfigVersion.cmake" <<CM
set(PACKAGE_VERSION "$version")
if(PACKAGE_FIND_VERSION VERSION_GREATER PACKAGE_VERSION)
  set(PACKAGE_VERSION_COMPATIBLE FALSE)
else()
  set(PACKAGE_VERSION_COMPATIBLE TRUE)
endif()
CM
cat > "$prefix/lib/cmake/powerbev/powerbevConfig.cmake" <<'CM'
# find_package(powerbev): imported targets powerbev::powerbev (shared) and powerbev::static.
get_filename_component(_powerbev_prefix "${CMAKE_CURRENT_LIST_DIR}/../../.." ABSOLUTE)
if(NOT TARGET powerbev::powerbev)
  add_library(powerbev::powerbev SHARED IMPORTED)
  set_target_properties(powerbev::powerbev PROPERTIES
    IMPORTED_LOCATION "${_powerbev_prefix}/lib/libpowerbev.so"
    IMPORTED_SONAME "libpowerbev.so"
    INTERFACE_INCLUDE_DIRECTORIES "${_powerbev_prefix}/include")
  add_library(powerbev::static STATIC IMPORTED)
  set_target_properties(powerbev::static PROPERTIES
    IMPORTED_LOCATION "${_powerbev_prefix}/lib/libpowerbev.a"
    INTERFACE_INCLUDE_DIRECTORIES "${_powerbev_prefix}/include"
    INTERFACE_LINK_LIBRARIES "gcc_s;util;rt;pthread;m;dl")
endif()
set(powerbev_FOUND TRUE)
CM
echo "installed powerbev $version into $prefix"
