add_library(revisit_storage database.cc sqlite_database.cc postgres_database.cc copy.cc)
add_library(revisit::storage ALIAS revisit_storage)
revisit_headers(revisit_storage storage INTERNAL place_query.h)
target_link_libraries(revisit_storage PUBLIC revisit::common SQLite::SQLite3 Threads::Threads PRIVATE PostgreSQL::PostgreSQL)

# revisit-copy-db: maps from one database to another (storage/copy.h).
add_executable(revisit-copy-db copy_main.cc)
target_link_libraries(revisit-copy-db PRIVATE revisit::storage CLI11::CLI11)
